"""The evaluation curves of run directories side by side, as one CSV.

    python -m experiments.compare_runs runs/twin runs/sim                 # to stdout
    python -m experiments.compare_runs runs/twin runs/sim --out curves.csv

Any run that logs `eval/measure` and `eval/success` to its `metrics.jsonl` compares: a simulated
run (`experiments.train`, step = env steps per seed) and a twin's learner (`experiments.robot`,
step = transitions held) at the same budget evaluate at the same steps. One row per step at which
any run evaluated; for each run, named by its directory, its mean over seeds of each metric, empty
where it has no evaluation at that step. A run directory without an evaluation ends with one
`error:` line and exit status 1.
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
from pathlib import Path

from r3l_jax.run_log import read_metrics

METRICS = ("eval/measure", "eval/success")


def evaluation_curve(run_dir: Path) -> dict[int, dict]:
    """{step: {metric: mean over seeds, None where non-finite}} of the run's evaluations."""
    return {r["step"]: {m: r.get(m) for m in METRICS} for r in read_metrics(run_dir) if METRICS[0] in r}


def side_by_side(curves: dict[str, dict[int, dict]]) -> list[list]:
    """The CSV's rows, header first: `step`, then `<name>/<metric>` for each run and metric."""
    header = ["step"] + [f"{name}/{metric}" for name in curves for metric in METRICS]
    steps = sorted(set().union(*curves.values()))
    rows = [[step] + [curve.get(step, {}).get(m) for curve in curves.values() for m in METRICS] for step in steps]
    return [header, *rows]


def csv_text(rows: list[list]) -> str:
    text = io.StringIO(newline="")
    csv.writer(text).writerows(rows)
    return text.getvalue()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run_dirs", nargs="+", type=Path, help="run directories, each with its metrics.jsonl")
    parser.add_argument("--out", type=Path, help="the CSV file (default: stdout)")
    args = parser.parse_args(argv)
    names = [path.absolute().name for path in args.run_dirs]
    if len(set(names)) < len(names):
        parser.error(f"the runs are named by their directories, and these repeat a name: {' '.join(names)}")
    try:
        curves = {name: evaluation_curve(path) for name, path in zip(names, args.run_dirs)}
        empty = [str(path) for path, curve in zip(args.run_dirs, curves.values()) if not curve]
        if empty:
            raise ValueError(f"no evaluation logged in {', '.join(empty)}")
        text = csv_text(side_by_side(curves))
        if args.out is None:
            sys.stdout.write(text)
        else:
            args.out.write_text(text)
    except (OSError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
