"""The command line of `experiments.figures`: `python -m experiments.figures SWEEP_DIR [--out DIR]`.

Exit status 1, with one line on stderr, when the sweep cannot be read or its figures cannot be written.
"""

from __future__ import annotations

import argparse
import sys

from experiments import figures


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        # As the other experiments' usage lines name them (`train.py`, `sweep.py`); argparse would say `__main__.py`.
        prog="figures.py",
        description=figures.__doc__.split("\n")[0],
    )
    parser.add_argument("sweep_dir", help="a sweep directory: <task>/<method>/ run directories")
    parser.add_argument("--out", help=f"where figures go (default: SWEEP_DIR/{figures.DEFAULT_OUT}/)")
    parser.add_argument("--fig5-method", default="vice", help="the method of Fig. 5 (default: vice)")
    parser.add_argument("--no-progress", action="store_true")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        written = figures.write_figures(args.sweep_dir, args.out, args.fig5_method, not args.no_progress)
    except (figures.FiguresError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(f"{len(written) - 1} files in {written[0].parent if len(written) > 1 else '-'}; summary: {written[-1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
