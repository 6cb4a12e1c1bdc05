"""Reproduce the paper's simulated figures: every (task, method) trained with its seeds vmapped.

    python -m experiments.sweep --seeds 10                      # Fig. 7's five methods on the three tasks
    python -m experiments.sweep --seeds 10 --plan               # its runs, budgets and estimated time; runs nothing
    python -m experiments.sweep --seeds 10 --figures 4          # the eight Fig. 4 cells on the free object
    python -m experiments.sweep --tasks valve --profile cpu --out runs/valve_cpu
    python -m experiments.sweep ... --resume                    # skip finished runs, resume interrupted ones
    python -m experiments.sweep ... --resume --env-steps 400000 # and extend finished runs to 400 K steps
    python -m experiments.sweep ... --set iteration.turn_length=100  # any config field, in every run

Each run lives in `<out>/<task>/<method>/` (see `experiments.train`); a reset controller on a task with
several reset states (the free object's three, which the paper averages) runs once toward each, in
`<out>/<task>/<method>/reset_goal_<K>/`. `<out>/sweep.json` records the sweep's arguments, so a
directory holding another sweep is refused. The methods with a VAE pretrain the same one for a task
and seed, so the first run stores it in `<out>/vae_cache/` (or `--vae-cache DIR`) and the others read
it: the same parameters, bit for bit, without its images rendered or its steps trained again.
`--env-steps` (default: each task's budget in the profile) is a run's length, not its identity: a
resumed sweep may raise it, and every run that has finished fewer steps goes on from its last
checkpoint (on an accelerator lent for minutes at a time, a sweep can grow in chunks). The figures
are written at the end. The sweep prints its plan first (`plan_text`), and `--plan` prints it alone.
Every run spreads its seeds over all visible devices (and hosts); process 0 writes the files.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import textwrap
import time
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import jax

import envs
from experiments import figures, train
from experiments.figures.runs import reset_state_count, reset_state_dir
from experiments.profiles import PROFILES, RunConfig, estimated_rate
from r3l_jax import checkpoint, methods, sharding
from r3l_jax.run_log import named_in_errors, replace_file, show_messages

SWEEP_FILE = "sweep.json"
# Where the sweep's runs keep the VAEs they pretrained, unless --vae-cache names another folder.
VAE_CACHE_DIR = "vae_cache"
FIGURES = ("4", "5", "7", "all")
RESET_GOAL_KEY = train.FLAG_KEYS["reset_goal"]


def planned_runs(tasks: list[str], method_names: list[str] | None, figure: str) -> list[tuple[str, str]]:
    """(task, method) pairs: the methods asked for, else those the figures need."""
    if method_names:
        return [(task, method) for task in tasks for method in method_names]
    runs = []
    if figure in ("7", "5", "all"):
        runs += [(task, method) for task in tasks for method in methods.FIG7_METHODS]
    if figure in ("4", "all"):
        fig4_task = "free_object" if "free_object" in tasks else tasks[0]
        runs += [(fig4_task, cell.name) for cell in methods.FIG4_CELLS]
    return list(dict.fromkeys(runs))


class PlannedRun(NamedTuple):
    task: str
    method: str
    reset_goal: int | None  # the reset state a reset controller learns toward; None: the config's own


def reset_goals_to_run(task: str, method: str) -> list[int | None]:
    """Every reset state of the task for a reset controller where it has several (the paper averages the
    free object's three), else [None]: one run, toward reset state 0 where the method has one."""
    count = reset_state_count(task, method)
    return list(range(count)) if count > 1 else [None]


def runs_per_reset_state(runs: list[tuple[str, str]]) -> list[PlannedRun]:
    """The sweep's runs: one per (task, method) and reset state to run (`reset_goals_to_run`)."""
    return [PlannedRun(task, method, goal) for task, method in runs for goal in reset_goals_to_run(task, method)]


def run_directory(out: Path, run: PlannedRun) -> Path:
    """`<out>/<task>/<method>/`, with the reset state's own directory below it where the task has several.

    Reset states go below the method's directory so that the method stays one directory to the figures
    (they pool the reset states they find in it) while each reset state is a whole `experiments.train`
    run directory that resumes by itself. A task with one reset state keeps `<task>/<method>/`, so
    sweeps written before still resume and draw."""
    method_dir = out / run.task / run.method
    return method_dir if run.reset_goal is None else method_dir / reset_state_dir(run.reset_goal)


def run_name(run: PlannedRun) -> str:
    return f"{run.task} {run.method}" + ("" if run.reset_goal is None else f" reset state {run.reset_goal}")


def check_reset_state_layout(out: Path, runs: list[PlannedRun]) -> None:
    """Refuse a method directory holding a run itself where this sweep runs each reset state below it:
    sweeps before ran reset state 0 alone there, and a new run below it would hide inside the old one."""
    for run in runs:
        method_dir = out / run.task / run.method
        if run.reset_goal is not None and (method_dir / train.CONFIG_FILE).exists():
            moved = method_dir / reset_state_dir(0)
            raise train.RunError(
                f"{method_dir} holds a run of one reset state, as sweeps wrote before they ran every reset state "
                f"of {run.task}; to go on with it, move it to {moved}/ (`mv {method_dir} {method_dir}.old && "
                f"mkdir {method_dir} && mv {method_dir}.old {moved}`; sweeps ran reset state 0), or delete it"
            )


def check_sweep_record(out: Path, record: dict, resume: bool) -> None:
    """RunError unless `out` is new, or holds this sweep and `resume` is given; reads only."""
    path = out / SWEEP_FILE
    if path.exists():
        stored = json.loads(path.read_text())
        if stored != record:
            changed = sorted(k for k in set(stored) | set(record) if stored.get(k) != record.get(k))
            raise train.RunError(f"{out} holds another sweep (differs in {', '.join(changed)}); choose another --out")
        if not resume:
            raise train.RunError(f"{out} already holds this sweep; pass --resume to continue it")
    elif train.holds_files(out):
        raise train.RunError(f"{out} is not empty and holds no {SWEEP_FILE}: not a sweep directory")


def write_sweep_record(out: Path, record: dict) -> None:
    """`out/sweep.json`, where it is not yet, once every process has checked the directory."""
    new = not (out / SWEEP_FILE).exists()
    sharding.barrier("sweep directory checked")  # so every process has looked before process 0 writes
    if new and sharding.is_writer():
        out.mkdir(parents=True, exist_ok=True)
        replace_file(out / SWEEP_FILE, json.dumps(record, indent=2))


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


def run_arguments(args: argparse.Namespace, profile: str, run: PlannedRun, run_dir: Path) -> list[str]:
    """The `experiments.train` command line of one run of the sweep."""
    argv = ["--task", run.task, "--method", run.method, "--seeds", str(args.seeds), "--out", str(run_dir)]
    argv += ["--profile", profile, "--seed", str(args.seed)]
    argv += [] if run.reset_goal is None else ["--reset-goal", str(run.reset_goal)]
    argv += ["--no-progress"] if args.no_progress else []
    argv += [] if args.env_steps is None else ["--env-steps", str(args.env_steps)]
    return argv + [word for setting in args.set for word in ("--set", setting)]


class Plan(NamedTuple):
    """A sweep checked as its run checks it before writing anything."""

    out: Path
    profile: str
    runs: list[PlannedRun]
    configs: list[RunConfig]
    record: dict  # what sweep.json holds


def make_plan(args: argparse.Namespace) -> Plan:
    """The sweep of `args`, every run's config built and the directory checked: a bad argument or a
    directory holding something else raises here, as the run would, and nothing is written."""
    out = Path(args.out)
    train.check_directory(out)
    profile = train.resolve_profile(args.profile)
    pairs = planned_runs(args.tasks, args.methods, args.figures)
    runs = runs_per_reset_state(pairs)
    configs = [
        train.config_from_args(train.parse_args(run_arguments(args, profile, run, run_directory(out, run))))
        for run in runs
    ]
    # The (task, method) pairs, not their reset states: a sweep made before reset controllers ran every
    # reset state is the same sweep, and resuming it runs the reset states it lacks.
    record = {"seeds": args.seeds, "profile": profile, "runs": [list(r) for r in pairs], "seed": args.seed}
    if args.set:  # absent otherwise, so that sweeps made before --set existed still resume
        record["set"] = args.set
    check_reset_state_layout(out, runs)
    check_sweep_record(out, record, args.resume)
    return Plan(out, profile, runs, configs, record)


def profile_reason(asked: str) -> str:
    """Why the sweep runs the profile it does."""
    if asked != "auto":
        return "--profile"
    device = jax.devices()[0]
    if device.platform == "cpu":
        return "auto: no accelerator is visible"
    return f"auto: an accelerator is visible, {jax.device_count()} x {device.device_kind}"


def steps_left(run_dir: Path, env_steps: int) -> int:
    """The env steps per seed a run has still to make: all of them, or those after its last checkpoint."""
    if finished_summary(run_dir, env_steps) is not None:
        return 0
    return env_steps - (checkpoint.latest_step(run_dir) or 0)


def duration(seconds: float) -> str:
    """`seconds` in whole minutes, at least one: an estimate has no finer grain."""
    minutes = round(seconds / 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes:02d} min" if hours else f"{max(minutes, 1)} min"


def plan_text(plan: Plan, args: argparse.Namespace) -> str:
    """The runs the sweep makes, each one's budget and estimated training time, and where the figures go."""
    devices = len(sharding.seed_devices(args.seeds))
    rate = estimated_rate(plan.profile, args.seeds // devices)
    lines = [
        f"plan: {len(plan.runs)} runs of {args.seeds} seeds each (a run's seeds train together, "
        f"{args.seeds // devices} on each of {devices} device(s)), into {plan.out}/",
        f"  profile: {plan.profile} ({profile_reason(args.profile)})",
    ]
    width = max(len(run_name(run)) for run in plan.runs)
    number_width = len(str(len(plan.runs)))
    total = 0.0
    for index, (run, config) in enumerate(zip(plan.runs, plan.configs)):
        left = steps_left(run_directory(plan.out, run), config.env_steps)
        budget = f"{config.env_steps:>9,} env steps per seed"
        if left == 0:
            budget += ", finished"
        elif left < config.env_steps:
            budget += f", {left:,} left"
        estimate = "" if rate is None or left == 0 else f", ~{duration(left / rate)}"
        number = f"[{index + 1:>{number_width}}/{len(plan.runs)}]"
        lines.append(f"  {number} {run_name(run):<{width}}  {budget}{estimate}")
        total += left
    if rate is None:
        lines.append(f"  wall clock: no estimate (the {plan.profile} profile has no measured rate)")
    else:
        estimate = (
            f"wall clock: ~{duration(total / rate)} of training, an estimate from the {plan.profile} profile's "
            f"measured rates of R3L on the valve ({rate:.1f} env steps/s per seed at {args.seeds // devices} seeds "
            "a device); other methods and machines run at other rates, and goal examples, VAE pretraining, "
            "compiles and evaluations add to it"
        )
        lines.append(textwrap.fill(estimate, 100, initial_indent="  ", subsequent_indent="    "))
    lines.append(f"  figures: {plan.out / figures.DEFAULT_OUT}/ and {plan.out / figures.REPORT_FILE}")
    return "\n".join(lines)


def run_sweep(args: argparse.Namespace, stop: Sequence[int] = ()) -> list[dict]:
    """Every run of the sweep, then its figures; `stop` as `train.train` takes it. Its plan first."""
    plan = make_plan(args)
    print(plan_text(plan, args), flush=True)
    runs, out, profile = plan.runs, plan.out, plan.profile
    with train.held(out):
        check_reset_state_layout(out, runs)  # again, now that no other process can change it
        check_sweep_record(out, plan.record, args.resume)
        write_sweep_record(out, plan.record)
        summaries, start = [], time.perf_counter()
        # The sweep's methods with a VAE train the same one per task and seed: the first trains it.
        vae_cache = out / VAE_CACHE_DIR if args.vae_cache is None else args.vae_cache
        for index, (run, config) in enumerate(zip(runs, plan.configs)):
            run_dir = run_directory(out, run)
            finished = finished_summary(run_dir, config.env_steps)
            if finished is not None:
                print(f"[{index + 1}/{len(runs)}] {run_name(run)}: done already", flush=True)
                summaries.append(finished)
                continue
            if signum := train.stop_asked(stop):
                raise train.Interrupted(signum, f"stopped before {run_name(run)}")
            print(f"[{index + 1}/{len(runs)}] {run_name(run)} ({profile}, {args.seeds} seeds)", flush=True)
            resume = train.holds_files(run_dir)
            summaries.append(
                train.train(
                    config, args.seeds, run_dir, resume, None, not args.no_progress, args.videos, stop, vae_cache
                )
            )
            elapsed = time.perf_counter() - start
            print(f"  finished in {elapsed:.0f} s of the sweep so far", flush=True)
        if sharding.is_writer():
            with named_in_errors(out / figures.DEFAULT_OUT):
                written = figures.write_figures(out, progress=not args.no_progress)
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
    parser.add_argument("--plan", action="store_true", help="print the runs, their budgets and an estimate, and exit")
    train.add_common_arguments(parser)
    parser.set_defaults(seed=0)
    args = parser.parse_args(argv)
    train.check_common_arguments(parser, args)
    if args.env_steps is not None and args.env_steps < 1:
        parser.error(f"--env-steps must be >= 1, got {args.env_steps}")
    if RESET_GOAL_KEY in (setting.partition("=")[0].strip() for setting in args.set):
        # Refused here: a run's own refusal points to --reset-goal, which a sweep does not take.
        parser.error(
            f"--set {RESET_GOAL_KEY}: a sweep runs a reset controller toward every reset state of its task; "
            "experiments.train --reset-goal K runs one"
        )
    return args


def resume_command(argv: list[str]) -> str:
    """The command that goes on with the sweep of `argv`."""
    return shlex.join(["python", "-m", "experiments.sweep", *argv, *([] if "--resume" in argv else ["--resume"])])


def main(argv=None) -> int:
    show_messages()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    sharding.initialize_distributed()
    print(f"devices: {jax.devices()}", flush=True)
    try:
        if args.plan:
            print(plan_text(make_plan(args), args))
            return 0
        with train.stop_signals() as stop:
            run_sweep(args, stop)
    except train.Interrupted as interrupt:
        print(f"{interrupt}; resume the sweep with: {resume_command(argv)}", file=sys.stderr)
        return 128 + interrupt.signum
    except (train.RunError, figures.FiguresError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except OSError as error:
        print(f"error: {train.failed_file(error)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
