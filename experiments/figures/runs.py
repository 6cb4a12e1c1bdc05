"""A sweep's runs as the figures read them, and the statistics every figure draws from them.

`load_sweep` reads every run directory of a sweep (`Run`, one `Series` per metric and seed) and
refuses, with a `FiguresError` naming the file, what it cannot place; `method_runs` pools a reset
controller's runs of several reset states into one method. The statistics are the mean over seeds
with a percentile-bootstrap interval (`bootstrap_ci`, `curve`) and trailing means of the training
measure (`trailing_mean`, `smoothed_training`, `steps_to_threshold`).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import re
from pathlib import Path

import numpy as np
import scipy.stats

import envs
from r3l_jax import methods
from r3l_jax.run_log import JSONL, bar, read_metrics

CONFIG_FILE = "config.json"
SUMMARY_FILE = "summary.json"

EVAL_MEASURE = "eval/measure"
EVAL_SUCCESS = "eval/success"
# The training-time measure: the task's measure at the end of each of the task policy's turns, a
# training path's final value as an evaluation rollout's is its final value (the paper's Fig. 4 and 5).
TRAIN_MEASURE = "forward/train/turn_end_measure"
# The mean over every step of a turn, which runs have logged from their first cycle: where a run's
# training-time measure begins later, that run was resumed by a version that logs it.
STEP_MEASURE = "forward/train/eval_measure"

# Training records (one per cycle: H = 50 env steps per policy at the default turn length) in the trailing mean.
SMOOTHING_WINDOW = 10
CONFIDENCE = 0.95
BOOTSTRAP_BATCH_VALUES = 2**22

TASK_ORDER = ("beads", "valve", "free_object")  # Fig. 7's panels, left to right
RESET_STATE_DIR = re.compile(r"reset_goal_(\d+)")


class FiguresError(RuntimeError):
    """A sweep that cannot be drawn; the message says why."""


# -------------------------------------------------------------------------------------------- statistics


def bootstrap_ci(values, confidence: float = CONFIDENCE, resamples: int = 10_000, rng=None):
    """(mean, low, high) of the mean over seeds, with a percentile-bootstrap interval.

    `values` is [seeds] (scalars back) or [seeds, T] (arrays [T] back, one interval per time point,
    all from the same resamples of the seeds). With one seed, low = high = mean. `rng` is a
    `np.random.Generator` or a seed; None is seed 0, so the same data give the same figures.
    """
    values = np.asarray(values, dtype=float)
    if values.ndim not in (1, 2) or values.shape[0] < 1:
        raise ValueError(f"values must be [seeds] or [seeds, T] with seeds >= 1, got shape {values.shape}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    mean = values.mean(axis=0)
    if values.shape[0] == 1:  # scipy refuses a sample of one
        return mean, mean.copy(), mean.copy()
    interval = scipy.stats.bootstrap(
        (values,),
        np.mean,
        n_resamples=resamples,
        # Resamples in batches of about 4 M values, [T, batch, seeds], whatever the curve's length.
        batch=max(1, BOOTSTRAP_BATCH_VALUES // values.size),
        vectorized=True,
        axis=0,
        confidence_level=confidence,
        method="percentile",
        rng=np.random.default_rng(0 if rng is None else rng),
    ).confidence_interval
    return mean, interval.low, interval.high


def trailing_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Mean of every full trailing window along the last axis: length T - window + 1 (0 when T < window)."""
    values = np.asarray(values, dtype=float)
    if values.shape[-1] < window:
        return values[..., :0]
    return np.lib.stride_tricks.sliding_window_view(values, window, axis=-1).mean(axis=-1)


def lowest_smoothed(measure, window: int = SMOOTHING_WINDOW) -> float | None:
    """The lowest trailing mean of `measure`, or None before the first full window."""
    smoothed = trailing_mean(measure, window)
    return float(np.nanmin(smoothed)) if smoothed.size and not np.all(np.isnan(smoothed)) else None


def steps_to_threshold(steps, measure, threshold: float, window: int = SMOOTHING_WINDOW):
    """Env steps at the end of the first full trailing window whose mean `measure` is below `threshold`,
    or None where it never is."""
    smoothed = trailing_mean(measure, window)
    below = np.flatnonzero(smoothed < threshold)
    return int(np.asarray(steps)[below[0] + window - 1]) if below.size else None


# -------------------------------------------------------------------------------------------------- runs


@dataclasses.dataclass(frozen=True)
class Series:
    """One metric of a run, per seed: `values[seed, t]` at env steps `steps[t]` (NaN where not finite)."""

    steps: np.ndarray
    values: np.ndarray

    @property
    def empty(self) -> bool:
        return self.steps.size == 0 or self.values.shape[0] == 0


@dataclasses.dataclass(frozen=True)
class Run:
    task: str
    method: str
    path: Path
    complete: bool
    last_step: int  # the last env step with a record, 0 when there is none
    evaluation: Series
    success: Series
    training: Series
    # The training-time measure was not logged from the run's first cycle on (an older version made its start).
    training_starts_late: bool = False
    reset_goal: int | None = None  # K of a `<task>/<method>/reset_goal_<K>/` run directory
    pooled: tuple[Run, ...] = ()  # the reset states' runs whose seeds this one holds; () for one run directory


def reset_state_dir(reset_goal: int) -> str:
    """The directory, below its method's, of a reset controller's run toward reset state `reset_goal`."""
    return f"reset_goal_{reset_goal}"


def reset_state_count(task: str, method: str) -> int:
    """How many reset states `method` learns toward on `task`: all of the task's for a reset controller,
    0 for a method with none (or a task this version does not know)."""
    spec = methods.METHODS.get(method)
    if spec is None or spec.second is None or spec.second.goal != "reset" or task not in envs.TASKS:
        return 0
    return len(envs.TASKS[task].reset_goals)


def seed_series(records: list[dict], name: str) -> Series:
    """`name/seed_<i>` of every record that has it, as [seeds, records]."""
    pattern = re.compile(re.escape(name) + r"/seed_(\d+)$")
    keys = set().union(*records)
    seeds = sorted({int(m.group(1)) for key in keys if (m := pattern.match(key))})
    rows = [r for r in records if any(f"{name}/seed_{i}" in r for i in seeds)]
    values = np.array([[r.get(f"{name}/seed_{i}") for r in rows] for i in seeds], dtype=float)
    return Series(np.array([r["step"] for r in rows], dtype=np.int64), values.reshape(len(seeds), len(rows)))


def find_run_dirs(sweep_dir: Path) -> list[tuple[Path, int | None]]:
    """Every run directory with its reset state: `<task>/<method>/` (None), `<task>/<method>/reset_goal_<K>/` (K)."""
    found = {}
    for name in (CONFIG_FILE, JSONL):
        found |= {p.parent: None for p in sweep_dir.glob(f"*/*/{name}")}
        for p in sweep_dir.glob(f"*/*/reset_goal_*/{name}"):
            if match := RESET_STATE_DIR.fullmatch(p.parent.name):
                found[p.parent] = int(match[1])
    return sorted(found.items())


def _read_json(path: Path) -> dict:
    try:
        value = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise FiguresError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(value, dict):
        raise FiguresError(f"{path}: not a JSON object")
    return value


def load_run(run_dir: Path, reset_goal: int | None = None) -> Run:
    try:
        records = read_metrics(run_dir)
    except ValueError as e:
        raise FiguresError(str(e)) from e
    complete = (run_dir / SUMMARY_FILE).exists()
    if complete:
        _read_json(run_dir / SUMMARY_FILE)
    if (run_dir / CONFIG_FILE).exists():
        _read_json(run_dir / CONFIG_FILE)
    method_dir = run_dir if reset_goal is None else run_dir.parent
    training, step_measure = seed_series(records, TRAIN_MEASURE), seed_series(records, STEP_MEASURE)
    return Run(
        task=method_dir.parent.name,
        method=method_dir.name,
        path=run_dir,
        complete=complete,
        last_step=records[-1]["step"] if records else 0,
        evaluation=seed_series(records, EVAL_MEASURE),
        success=seed_series(records, EVAL_SUCCESS),
        training=training,
        training_starts_late=not step_measure.empty and (training.empty or training.steps[0] > step_measure.steps[0]),
        reset_goal=reset_goal,
    )


def check_reset_states(runs: list[Run]) -> None:
    """Reset-state runs only of a reset state their method has, and never beside a run in the method's own
    directory: that run is of some reset state too (reset state 0, where an earlier sweep wrote it), and
    which one is not for the figures to guess."""
    own_directory = {(r.task, r.method) for r in runs if r.reset_goal is None}
    for run in runs:
        if run.reset_goal is None:
            continue
        count = reset_state_count(run.task, run.method)
        if run.reset_goal >= count:
            raise FiguresError(
                f"{run.path}: {run.method} on {run.task} has {count} reset states, no reset state {run.reset_goal}"
            )
        if (run.task, run.method) in own_directory:
            raise FiguresError(
                f"{run.path.parent} holds a run of its own beside its reset states' runs; move it into "
                f"{reset_state_dir(0)}/ (or the reset state its config.json names) below it"
            )


def load_sweep(sweep_dir, progress: bool = False) -> list[Run]:
    """Every run of the sweep, all read before anything is drawn (`progress`: with a bar of them);
    FiguresError names what is wrong."""
    sweep_dir = Path(sweep_dir)
    if not sweep_dir.is_dir():
        raise FiguresError(f"{sweep_dir}: {'not a directory' if sweep_dir.exists() else 'no such directory'}")
    run_dirs = find_run_dirs(sweep_dir)
    if not run_dirs:
        raise FiguresError(
            f"{sweep_dir} holds no run directories (<task>/<method>/ with {CONFIG_FILE} or {JSONL}): not a sweep"
        )
    runs = []
    with bar(len(run_dirs), "figures: runs read", "run", progress) as reading:
        for run_dir, reset_goal in run_dirs:
            runs.append(load_run(run_dir, reset_goal))
            reading.update()
    check_reset_states(runs)
    return runs


def pooled_series(series: list[Series]) -> Series:
    """The seeds of every series stacked, at the env steps all of them have."""
    steps = functools.reduce(np.intersect1d, [s.steps for s in series])
    return Series(steps, np.concatenate([s.values[:, np.isin(s.steps, steps)] for s in series]))


def pooled_run(parts: list[Run]) -> Run:
    """A method's runs of its reset states as one run holding all their seeds, drawn up to the last env step
    they all have; it is complete once every reset state of the method has a complete run."""
    first = parts[0]
    count = reset_state_count(first.task, first.method)
    return Run(
        task=first.task,
        method=first.method,
        path=first.path if first.reset_goal is None else first.path.parent,
        complete=len(parts) == count and all(p.complete for p in parts),
        last_step=min(p.last_step for p in parts),
        evaluation=pooled_series([p.evaluation for p in parts]),
        success=pooled_series([p.success for p in parts]),
        training=pooled_series([p.training for p in parts]),
        training_starts_late=any(p.training_starts_late for p in parts),
        pooled=tuple(parts),
    )


def method_runs(runs: list[Run]) -> list[Run]:
    """One run per (task, method): a reset controller's runs of several reset states pooled into one.

    A run in the method's own directory on a task with several reset states (as sweeps wrote before
    they ran every reset state) is pooled too, so that it reads as one of them."""
    groups: dict[tuple[str, str], list[Run]] = {}
    for run in in_figure_order(runs):
        groups.setdefault((run.task, run.method), []).append(run)
    return [pooled_run(parts) if are_reset_states(parts) else parts[0] for parts in groups.values()]


def are_reset_states(parts: list[Run]) -> bool:
    """Whether a method's runs on a task stand for its reset states (a lone one in the method's own
    directory too, where the method has several)."""
    first = parts[0]
    return len(parts) > 1 or first.reset_goal is not None or reset_state_count(first.task, first.method) > 1


# ------------------------------------------------------------------------------------------------- order


def ordered_tasks(tasks) -> list[str]:
    tasks = set(tasks)
    return [t for t in TASK_ORDER if t in tasks] + sorted(tasks - set(TASK_ORDER))


def in_figure_order(runs: list[Run]) -> list[Run]:
    """Tasks in Fig. 7's order; methods in `methods.METHODS` order, then any unknown ones by name; then reset states."""
    task_rank = {task: i for i, task in enumerate(ordered_tasks(r.task for r in runs))}
    rank = {name: i for i, name in enumerate(methods.METHODS)}
    # A run in the method's own directory sorts as reset state 0: the two never both exist (`check_reset_states`).
    return sorted(runs, key=lambda r: (task_rank[r.task], rank.get(r.method, len(rank)), r.method, r.reset_goal or 0))


def runs_by_task(runs: list[Run]) -> dict[str, dict[str, Run]]:
    """{task: {method: run}} of one run per (task, method) (`method_runs`), in figure order."""
    table: dict[str, dict[str, Run]] = {}
    for run in in_figure_order(runs):
        table.setdefault(run.task, {})[run.method] = run
    return table


# ------------------------------------------------------------------------------------------------ curves


@dataclasses.dataclass(frozen=True)
class Curve:
    """Mean over seeds and its bootstrap interval at each env step."""

    steps: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    n_seeds: int


def curve(series: Series) -> Curve:
    mean, low, high = bootstrap_ci(series.values)
    return Curve(series.steps, mean, low, high, series.values.shape[0])


def smoothed_training(series: Series, window: int = SMOOTHING_WINDOW) -> Series:
    """Each seed's training measure as a trailing mean, at the env step ending each window."""
    return Series(series.steps[window - 1 :], trailing_mean(series.values, window))
