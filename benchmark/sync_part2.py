"""Copies part 2 (run support, from its marker line to the end of the file) from dqn.py into dqn_polyak.py and
dqn_atari.py, so that the three scripts share it word for word.

    python benchmark/sync_part2.py          # after editing part 2 of dqn.py
    python benchmark/sync_part2.py --check  # exit 1, naming the scripts, if a copy differs from dqn.py's

Edit part 2 in dqn.py only; part 1 of each script is its own.
"""

import argparse
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MARKER = "# ================================================================ part 2: run support\n"
COPIES = ["dqn_polyak.py", "dqn_atari.py"]


def split(script: str) -> tuple[str, str]:
    """(part 1, part 2) of a script."""
    text = open(os.path.join(ROOT, script), encoding="utf-8").read()
    if text.count(MARKER) != 1:
        sys.exit(f"sync_part2.py: {script} has {text.count(MARKER)} part-2 marker lines, not one: {MARKER.strip()}")
    start = text.index(MARKER)
    return text[:start], text[start:]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only check that the copies are identical")
    cli = parser.parse_args()
    _, source = split("dqn.py")
    differ = []
    for script in COPIES:
        part1, part2 = split(script)
        if part2 == source:
            continue
        differ.append(script)
        if not cli.check:
            with open(os.path.join(ROOT, script), "w", encoding="utf-8") as f:
                f.write(part1 + source)
            print(f"{script}: part 2 copied from dqn.py")
    if cli.check and differ:
        sys.exit(f"part 2 of {', '.join(differ)} differs from dqn.py's: run python benchmark/sync_part2.py")


if __name__ == "__main__":
    main()
