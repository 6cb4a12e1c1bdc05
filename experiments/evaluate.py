"""Evaluate any checkpoint of a run again, and watch it: the measures per seed and start, and GIFs.

    python -m experiments.evaluate runs/x                          # the newest checkpoint
    python -m experiments.evaluate runs/x --step 200000 --videos 8 # another one, from all 8 starts

It runs the run's own evaluation (`r3l_jax.iteration.make_evaluate`, with the run's evaluation key
folded with the checkpoint's env step), so its numbers are the ones the run logged at that step.
It writes `evaluations/<step>.json` (measure and success per seed and start) and
`videos/<step>/eval_start_<i>.gif` (seed 0) into the run directory, and refuses to replace them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np

from experiments import train
from r3l_jax import checkpoint, sharding
from r3l_jax import iteration as it
from r3l_jax.run_log import show_messages, timed

EVALUATIONS_DIR = "evaluations"


def evaluate_checkpoint(run_dir: Path, step: int | None, videos: int, progress: bool = False) -> dict:
    config, seeds = train.stored_run(run_dir)
    steps = checkpoint.complete_steps(run_dir)
    if not steps:
        raise train.RunError(f"{run_dir} holds no complete checkpoint")
    if step is not None and step not in steps:
        raise train.RunError(f"{run_dir} has no checkpoint at step {step}; it has {', '.join(map(str, steps))}")
    step = steps[-1] if step is None else step
    record_path = run_dir / EVALUATIONS_DIR / f"{step}.json"
    video_dir = run_dir / "videos" / str(step)
    for path in (record_path, video_dir):
        if path.exists():
            raise train.RunError(f"{path} exists already; move it away to evaluate step {step} again")

    iteration = it.make_iteration(config.iteration, seeds)
    states, step = train.restored_states(run_dir, iteration, config, seeds, step)
    key = jax.random.fold_in(train.evaluation_key(config), step)
    show = progress and sharding.is_writer()
    with timed(f"compiling and running the evaluation ({seeds} seeds x {len(iteration.env.eval_starts)} starts)", show):
        measures = iteration.placement.to_host(it.make_evaluate(iteration, seeds)(states, key))
    record = {
        "task": config.iteration.task,
        "method": config.iteration.method,
        "env_steps": step,
        "eval_measure": np.asarray(measures["eval/measure"]).tolist(),
        "eval_success": np.asarray(measures["eval/success"]).tolist(),
    }
    if sharding.is_writer():
        record_path.parent.mkdir(exist_ok=True)
        record_path.write_text(json.dumps(record, indent=2))
        record["videos"] = [str(p) for p in train.write_videos(video_dir, iteration, states, videos, key, show)]
    return record


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run_dir", help="a run directory of experiments.train")
    parser.add_argument("--step", type=int, help="the checkpoint's env step (default: the newest)")
    parser.add_argument("--videos", type=int, default=3, help="GIFs of seed 0 from the first N evaluation starts")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if args.videos < 0:
        parser.error(f"--videos must be >= 0, got {args.videos}")
    return args


def main(argv=None) -> int:
    show_messages()
    args = parse_args(argv)
    sharding.initialize_distributed()
    try:
        record = evaluate_checkpoint(Path(args.run_dir), args.step, args.videos, not args.no_progress)
    except (train.RunError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    measure, success = np.asarray(record["eval_measure"]), np.asarray(record["eval_success"])
    print(f"{record['task']} {record['method']} at {record['env_steps']} env steps, per seed:")
    print(f"  evaluation measure (mean over starts): {np.round(measure.mean(axis=1), 4).tolist()}")
    print(f"  starts solved: {success.sum(axis=1).astype(int).tolist()} of {success.shape[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
