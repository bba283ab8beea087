"""The scripts' shape: part 2 (run support) is one text in the three scripts, and dqn_polyak.py differs from
dqn.py only by what makes it the Polyak variant."""

import difflib
import os
import subprocess
import sys

from helpers import ROOT

MARKER = "# ================================================================ part 2: run support\n"


def part2(script: str) -> str:
    text = open(os.path.join(ROOT, script), encoding="utf-8").read()
    assert text.count(MARKER) == 1, f"{script} has no single part-2 marker line"
    return text[text.index(MARKER) :]


def test_part_2_is_the_same_text_in_the_three_scripts():
    source = part2("dqn.py")
    for script in ("dqn_polyak.py", "dqn_atari.py"):
        assert part2(script) == source, f"part 2 of {script} differs from dqn.py's: run python benchmark/sync_part2.py"


def test_sync_part2_check_fails_on_a_copy_that_differs(tmp_path):
    """benchmark/sync_part2.py --check, on a copy of the repository whose dqn_atari.py has one changed line."""
    for name in ("dqn.py", "dqn_polyak.py", "dqn_atari.py"):
        text = open(os.path.join(ROOT, name), encoding="utf-8").read()
        if name == "dqn_atari.py":
            text = text.replace("def require(", "def require_(")
        (tmp_path / name).write_text(text, encoding="utf-8")
    (tmp_path / "benchmark").mkdir()
    (tmp_path / "benchmark" / "sync_part2.py").write_text(open(os.path.join(ROOT, "benchmark", "sync_part2.py")).read())
    check = [sys.executable, str(tmp_path / "benchmark" / "sync_part2.py"), "--check"]
    proc = subprocess.run(check, capture_output=True, text=True)
    assert proc.returncode == 1 and "part 2 of dqn_atari.py differs" in proc.stderr
    subprocess.run(check[:-1], check=True, capture_output=True)  # the copy, made again from dqn.py
    assert subprocess.run(check, capture_output=True).returncode == 0


def test_dqn_polyak_differs_from_dqn_only_by_the_variant():
    def lines(name):
        return open(os.path.join(ROOT, name), encoding="utf-8").read().splitlines()

    changed = [
        line[1:].strip()
        for line in difflib.unified_diff(lines("dqn.py"), lines("dqn_polyak.py"), n=0)
        if line[:1] in "+-" and line[:3] not in ("+++", "---")
    ]
    assert len(changed) <= 12, changed  # the header, tau's default, target_network_frequency, the update's place
    assert any("tau: float = 0.05" in line for line in changed)


def test_one_tensorboard_reader_serves_the_tools_and_the_tests():
    """benchmark/tb.py is the one place that reads TensorBoard's event files; the tools and tests import it."""
    readers = []
    for folder in ("benchmark", "tests"):
        for name in sorted(os.listdir(os.path.join(ROOT, folder))):
            if name.endswith(".py") and "EventAccumulator" + "(" in open(os.path.join(ROOT, folder, name)).read():
                readers.append(f"{folder}/{name}")
    assert readers == ["benchmark/tb.py"]
