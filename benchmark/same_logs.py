"""Do two runs log the same training? Compares their TensorBoard scalars tag by tag.

    python benchmark/same_logs.py RUN_DIR_A RUN_DIR_B

Used to show that a change of the code (a restructuring, a faster op) changed no behaviour: run the
same command line with the old and the new script, then compare. Prints, for each of the tags that
depend only on the algorithm (returns, lengths, losses, Q-values, ε), how many values were logged
and whether they are identical, else the first step where they differ. Wall-clock tags (SPS) are
left out. Exits 1 if any compared tag differs.
"""

import argparse
import os
import sys

from tb import scalars  # benchmark/tb.py: the TensorBoard reader

TAGS = (
    "charts/episodic_return",
    "charts/episodic_length",
    "charts/epsilon",
    "losses/td_loss",
    "losses/q_values",
    "eval/episodic_return",
)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dirs", nargs=2, metavar="RUN_DIR", help="two run directories (runs/ENV__EXP__SEED__TIME)")
    opts = parser.parse_args()
    for run_dir in opts.run_dirs:
        if not os.path.isdir(run_dir):
            sys.exit(f"same_logs.py: error: {run_dir} is not a run directory (runs/ENV__EXP__SEED__TIME)")
    a, b = scalars(opts.run_dirs[0]), scalars(opts.run_dirs[1])
    differ = False
    for tag in TAGS:
        if tag not in a and tag not in b:
            continue
        xs, ys = a.get(tag, []), b.get(tag, [])
        if xs == ys:
            print(f"{tag}: {len(xs)} values, identical")
            continue
        differ = True
        first = next((i for i, (x, y) in enumerate(zip(xs, ys)) if x != y), min(len(xs), len(ys)))
        print(
            f"{tag}: DIFFERENT ({len(xs)} and {len(ys)} values; first difference at value {first}: "
            f"{xs[first] if first < len(xs) else '-'} against {ys[first] if first < len(ys) else '-'})"
        )
    sys.exit(1 if differ else 0)


if __name__ == "__main__":
    main()
