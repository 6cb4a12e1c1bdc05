"""Reproduce the paper's simulated figures: every (task, method) trained with its seeds vmapped.

    python -m experiments.sweep --seeds 10                      # Fig. 7's five methods on the three tasks
    python -m experiments.sweep --seeds 10 --figures 4          # the eight Fig. 4 cells on the free object
    python -m experiments.sweep --tasks valve --profile cpu --out runs/valve_cpu
    python -m experiments.sweep ... --resume                    # skip finished runs, resume interrupted ones
    python -m experiments.sweep ... --resume --env-steps 400000 # and extend finished runs to 400 K steps
    python -m experiments.sweep ... --set iteration.turn_length=100  # any config field, in every run

Each run lives in `<out>/<task>/<method>/` (see `experiments.train`); `<out>/sweep.json` records the
sweep's arguments, so a directory holding another sweep is refused. `--env-steps` (default: each
task's budget in the profile) is a run's length, not its identity: a resumed sweep may raise it, and
every run that has finished fewer steps goes on from its last checkpoint (on an accelerator lent for
minutes at a time, a sweep can grow in chunks). The figures are written at the end.
Every run spreads its seeds over all visible devices (and hosts); process 0 writes the files.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

import envs
from experiments import train
from experiments.profiles import PROFILES
from r3l_jax import methods, sharding
from r3l_jax.run_log import show_messages

SWEEP_FILE = "sweep.json"
FIGURES = ("4", "5", "7", "all")


def planned_runs(tasks: list[str], method_names: list[str] | None, figures: str) -> list[tuple[str, str]]:
    """(task, method) pairs: the methods asked for, else those the figures need."""
    if method_names:
        return [(task, method) for task in tasks for method in method_names]
    runs = []
    if figures in ("7", "5", "all"):
        runs += [(task, method) for task in tasks for method in methods.FIG7_METHODS]
    if figures in ("4", "all"):
        fig4_task = "free_object" if "free_object" in tasks else tasks[0]
        runs += [(fig4_task, cell.name) for cell in methods.FIG4_CELLS]
    return list(dict.fromkeys(runs))


def check_sweep_dir(out: Path, record: dict, resume: bool) -> None:
    path = out / SWEEP_FILE
    new = not path.exists()
    if not new:
        stored = json.loads(path.read_text())
        if stored != record:
            changed = sorted(k for k in set(stored) | set(record) if stored.get(k) != record.get(k))
            raise train.RunError(f"{out} holds another sweep (differs in {', '.join(changed)}); choose another --out")
        if not resume:
            raise train.RunError(f"{out} already holds this sweep; pass --resume to continue it")
    elif out.exists() and any(out.iterdir()):
        raise train.RunError(f"{out} is not empty and holds no {SWEEP_FILE}: not a sweep directory")
    sharding.barrier("sweep directory checked")  # so every process has looked before process 0 writes
    if new and sharding.is_writer():
        out.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(record, indent=2))


def finished_summary(run_dir: Path, env_steps: int) -> dict | None:
    """The run's summary if it has finished at least `env_steps` env steps per seed, else None."""
    path = run_dir / train.SUMMARY_FILE
    if not path.exists():
        return None
    try:
        summary = json.loads(path.read_text())
        done = summary["env_steps"]
    except (json.JSONDecodeError, KeyError, TypeError) as error:
        raise train.RunError(
            f"{path} is unreadable ({error!r}); delete it and pass --resume to evaluate the run's last checkpoint again"
        ) from error
    return summary if done >= env_steps else None


def run_arguments(args: argparse.Namespace, profile: str, task: str, method: str, run_dir: Path) -> list[str]:
    """The `experiments.train` command line of one run of the sweep."""
    argv = ["--task", task, "--method", method, "--seeds", str(args.seeds), "--out", str(run_dir)]
    argv += ["--profile", profile, "--seed", str(args.seed)]
    argv += ["--no-progress"] if args.no_progress else []
    argv += [] if args.env_steps is None else ["--env-steps", str(args.env_steps)]
    return argv + [word for setting in args.set for word in ("--set", setting)]


def run_sweep(args: argparse.Namespace) -> list[dict]:
    out = Path(args.out)
    profile = train.resolve_profile(args.profile)
    runs = planned_runs(args.tasks, args.methods, args.figures)
    configs = [  # every run's config first, so that a bad --set writes nothing
        train.config_from_args(train.parse_args(run_arguments(args, profile, task, method, out / task / method)))
        for task, method in runs
    ]
    record = {"seeds": args.seeds, "profile": profile, "runs": [list(r) for r in runs], "seed": args.seed}
    if args.set:  # absent otherwise, so that sweeps made before --set existed still resume
        record["set"] = args.set
    check_sweep_dir(out, record, args.resume)
    summaries, start = [], time.perf_counter()
    for index, ((task, method), config) in enumerate(zip(runs, configs)):
        run_dir = out / task / method
        finished = finished_summary(run_dir, config.env_steps)
        if finished is not None:
            print(f"[{index + 1}/{len(runs)}] {task} {method}: done already", flush=True)
            summaries.append(finished)
            continue
        print(f"[{index + 1}/{len(runs)}] {task} {method} ({profile}, {args.seeds} seeds)", flush=True)
        resume = run_dir.exists() and any(run_dir.iterdir())
        summaries.append(train.train(config, args.seeds, run_dir, resume, None, not args.no_progress, args.videos))
        elapsed = time.perf_counter() - start
        print(f"  finished in {elapsed:.0f} s of the sweep so far", flush=True)
    if sharding.is_writer():
        from experiments import figures

        written = figures.write_figures(out)
        print(f"figures: {', '.join(str(p) for p in written)}")
    return summaries


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--tasks", nargs="+", default=list(envs.TASKS), choices=list(envs.TASKS))
    parser.add_argument(
        "--methods", nargs="+", choices=list(methods.METHODS), help="default: the methods the figures need"
    )
    parser.add_argument("--figures", default="7", choices=FIGURES)
    parser.add_argument("--profile", default="auto", choices=("auto",) + PROFILES)
    parser.add_argument("--out", default="runs/sweep")
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--env-steps", type=int, help="env steps per seed of every run (default: the profile's)")
    train.add_common_arguments(parser)
    parser.set_defaults(seed=0)
    args = parser.parse_args(argv)
    train.check_common_arguments(parser, args)
    if args.env_steps is not None and args.env_steps < 1:
        parser.error(f"--env-steps must be >= 1, got {args.env_steps}")
    return args


def main(argv=None) -> int:
    show_messages()
    args = parse_args(argv)
    sharding.initialize_distributed()
    print(f"devices: {jax.devices()}", flush=True)
    try:
        run_sweep(args)
    except (train.RunError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
