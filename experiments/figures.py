"""Figures 4, 5 and 7 of the paper, with their tables, from a sweep of `experiments.train` runs.

    python -m experiments.figures runs/NAME              # into runs/NAME/figures/, plus runs/NAME/summary.md
    python -m experiments.figures runs/NAME --out DIR    # everything, summary.md included, into DIR

A sweep directory holds one run directory per (task, method) at `<task>/<method>/`, as
`experiments.train --out` writes it; runs without `summary.json` are incomplete and are drawn up to
where they are. Every figure's numbers are also written as CSV, every table as Markdown.

A reset controller on a task with several reset states (the free object's three) has one run per
reset state, at `<task>/<method>/reset_goal_<K>/`. The figures draw it as one method whose samples
are the seeds of all its reset states, as the paper averages them, at the env steps they all have;
it is incomplete until every reset state has run to the end.

- Fig. 7: evaluation measure against env steps per seed, one line per method: the mean over seeds
  with a 95 % percentile-bootstrap band; the final values (each run's last evaluation) as a table.
- Fig. 4: env steps until the training-time measure of the task policy (mean over seeds, trailing
  mean over `SMOOTHING_WINDOW` training records) first falls below `FIG4_THRESHOLD`, per SAC cell,
  and the lowest value that smoothed measure reached (it ranks cells that never reach the threshold).
- Fig. 5: training-time against evaluation measure of one reset-free single-goal method (`vice`).

Nothing is written unless every run reads cleanly; figures are drawn in a temporary directory and
then moved into place.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import io
import json
import os
import re
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import scipy.stats
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from matplotlib.ticker import EngFormatter

import envs
from r3l_jax import methods
from r3l_jax.run_log import JSONL, bar, read_metrics, timed

CONFIG_FILE = "config.json"
SUMMARY_FILE = "summary.json"
REPORT_FILE = "summary.md"
DEFAULT_OUT = "figures"

EVAL_MEASURE = "eval/measure"
EVAL_SUCCESS = "eval/success"
TRAIN_MEASURE = "forward/train/eval_measure"

# The paper's Fig. 4 threshold on the free object's pose distance; other tasks' measures are compared to it as is.
FIG4_THRESHOLD = 0.15
# Training records (one per cycle: H = 50 env steps per policy at the default turn length) in the trailing mean.
SMOOTHING_WINDOW = 10
# Fig. 5's training curve is thinned to at most this many points: a paper-length run has ~20 000 cycles.
MAX_CURVE_POINTS = 400
CONFIDENCE = 0.95
BOOTSTRAP_BATCH_VALUES = 2**22

TASK_ORDER = ("beads", "valve", "free_object")  # Fig. 7's panels, left to right
TASK_TITLES = {"beads": "bead manipulation", "valve": "valve rotation", "free_object": "free object repositioning"}
MEASURE_LABELS = {
    "valve": "valve angle distance to goal (rad)",
    "beads": "bead distance to goal (m)",
    "free_object": "pose distance (|Δxy| / 0.25 m + |Δyaw| / π)",
}

METHOD_LABELS = {
    "r3l": "R3L",
    "vice": "VICE",
    "vice_vae": "VICE + VAE",
    "r3l_no_vae": "R3L w/o VAE",
    "reset_controller_vae": "Reset Controller + VAE",
    "sac_true": "SAC, true reward (oracle)",
}
# One colour per method name for every figure.
METHOD_COLOURS = {
    "r3l": "#d62728",
    "vice": "#1f77b4",
    "vice_vae": "#2ca02c",
    "r3l_no_vae": "#ff7f0e",
    "reset_controller_vae": "#9467bd",
    "sac_true": "#7f7f7f",
    "sac_state_true_resets": "#17becf",
    "sac_state_true_reset_free": "#0b6e79",
    "sac_state_vice_resets": "#bcbd22",
    "sac_state_vice_reset_free": "#6b6b12",
    "sac_pixels_true_resets": "#e377c2",
    "sac_pixels_true_reset_free": "#8c2d6f",
    "sac_pixels_vice_resets": "#c49c94",
    "sac_pixels_vice_reset_free": "#8c564b",
}
_FALLBACK_COLOURS = ("#393b79", "#637939", "#8c6d31", "#843c39", "#7b4173", "#3182bd", "#31a354", "#756bb1")
FIG4_CELL_NAMES = tuple(cell.name for cell in methods.FIG4_CELLS)
RESET_STATE_DIR = re.compile(r"reset_goal_(\d+)")


class FiguresError(RuntimeError):
    """A sweep that cannot be drawn; the message says why."""


# --------------------------------------------------------------------------------------------- statistics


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


def steps_to_threshold(steps, measure, threshold: float = FIG4_THRESHOLD, window: int = SMOOTHING_WINDOW):
    """Env steps at the end of the first full trailing window whose mean `measure` is below `threshold`,
    or None where it never is."""
    smoothed = trailing_mean(measure, window)
    below = np.flatnonzero(smoothed < threshold)
    return int(np.asarray(steps)[below[0] + window - 1]) if below.size else None


# ------------------------------------------------------------------------------------------------ runs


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
    return Run(
        task=method_dir.parent.name,
        method=method_dir.name,
        path=run_dir,
        complete=complete,
        last_step=records[-1]["step"] if records else 0,
        evaluation=seed_series(records, EVAL_MEASURE),
        success=seed_series(records, EVAL_SUCCESS),
        training=seed_series(records, TRAIN_MEASURE),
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


# ------------------------------------------------------------------------------------------ selections


def ordered_tasks(tasks) -> list[str]:
    tasks = set(tasks)
    return [t for t in TASK_ORDER if t in tasks] + sorted(tasks - set(TASK_ORDER))


def fig7_methods(present) -> list[str]:
    """Fig. 7's methods in the paper's order, then any other non-Fig.-4 method (e.g. the oracle)."""
    present = set(present) - set(FIG4_CELL_NAMES)
    return [m for m in methods.FIG7_METHODS if m in present] + sorted(present - set(methods.FIG7_METHODS))


def is_reset_free_single_goal(name: str) -> bool:
    method = methods.METHODS.get(name)
    return method is not None and method.second is None and method.resets == "none"


def choose_fig5_method(present, preferred: str) -> str | None:
    """`preferred` where it ran, else the first reset-free single-goal method that did."""
    if preferred in present:
        return preferred
    return next((m for m in methods.METHODS if m in present and is_reset_free_single_goal(m)), None)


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


def method_colour(name: str) -> str:
    if name in METHOD_COLOURS:
        return METHOD_COLOURS[name]
    # A stable pick (str hash is salted per process) so an unknown method keeps its colour between calls.
    return _FALLBACK_COLOURS[sum(name.encode()) % len(_FALLBACK_COLOURS)]


def method_label(name: str) -> str:
    if name in METHOD_LABELS:
        return METHOD_LABELS[name]
    method = methods.METHODS.get(name)
    if method is not None and name in FIG4_CELL_NAMES:
        return cell_label(method, ", ")
    return name


def reset_states_text(run: Run) -> str:
    """How many of its method's reset states a run pools, '' where the method has at most one."""
    count = reset_state_count(run.task, run.method)
    if count <= 1:
        return ""
    if len(run.pooled) == count:
        return f"mean of {count} reset states"
    return f"{len(run.pooled)} of {count} reset states"


def run_label(run: Run) -> str:
    text = reset_states_text(run)
    return method_label(run.method) + (f" ({text})" if text else "")


def legend_label(method: str, by_task: dict[str, dict[str, Run]]) -> str:
    """A method's label in the figure of every task, naming the tasks where it pools reset states."""
    notes = [
        f"{task.replace('_', ' ')}: {text}"
        for task, task_runs in by_task.items()
        if method in task_runs and (text := reset_states_text(task_runs[method]))
    ]
    return method_label(method) + (f" ({'; '.join(notes)})" if notes else "")


def cell_label(method: methods.Method, sep: str) -> str:
    resets = "resets" if method.resets == "episodic" else "reset-free"
    return sep.join((method.observation, f"{method.forward.extrinsic} reward", resets))


def measure_label(task: str) -> str:
    return MEASURE_LABELS.get(task, "evaluation measure")


def status(run: Run) -> str:
    return "complete" if run.complete else "incomplete"


def incomplete_mark(run: Run) -> str:
    return "" if run.complete else " (incomplete)"


# -------------------------------------------------------------------------------------------- numbers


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


def thinned(series: Series, max_points: int) -> Series:
    keep = np.unique(np.linspace(0, series.steps.size - 1, min(max_points, series.steps.size)).round().astype(int))
    return Series(series.steps[keep], series.values[:, keep])


def smoothed_training(series: Series, window: int = SMOOTHING_WINDOW) -> Series:
    """Each seed's training measure as a trailing mean, at the env step ending each window."""
    return Series(series.steps[window - 1 :], trailing_mean(series.values, window))


@dataclasses.dataclass(frozen=True)
class Final:
    run: Run
    step: int
    mean: float
    low: float
    high: float
    success: float


def final_value(run: Run) -> Final | None:
    """The run's last evaluation, or None before its first."""
    if run.evaluation.empty:
        return None
    mean, low, high = bootstrap_ci(run.evaluation.values[:, -1])
    success = float(np.mean(run.success.values[:, -1])) if not run.success.empty else float("nan")
    return Final(run, int(run.evaluation.steps[-1]), float(mean), float(low), float(high), success)


@dataclasses.dataclass(frozen=True)
class Fig4Cell:
    method: str
    run: Run | None
    steps: int | None  # env steps to the threshold; None: not reached, or no run
    lowest: float | None = None  # the lowest smoothed training measure; None: no full window yet

    @property
    def outcome(self) -> str:
        if self.run is None:
            return "no run"
        return "reached" if self.steps is not None else "not reached"


def fig4_cell(method: str, run: Run | None) -> Fig4Cell:
    if run is None or run.training.empty:
        return Fig4Cell(method, run, None)
    measure = run.training.values.mean(axis=0)
    return Fig4Cell(method, run, steps_to_threshold(run.training.steps, measure), lowest_smoothed(measure))


# ---------------------------------------------------------------------------------------------- files


def _number(x) -> str:
    return "" if x is None or not np.isfinite(x) else f"{float(x):.6g}"


def csv_text(header: list[str], rows: list[list]) -> str:
    text = io.StringIO(newline="")
    writer = csv.writer(text)
    writer.writerow(header)
    writer.writerows(rows)
    return text.getvalue()


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]) + "\n"


def _short(x: float) -> str:
    return "–" if not np.isfinite(x) else f"{x:.3g}"


def _steps(x: int) -> str:
    return f"{x:,}"


def new_figure(width: float, height: float) -> Figure:
    figure = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(figure)  # draws into memory: no display is ever needed
    return figure


def save(figure: Figure, path: Path) -> Path:
    figure.savefig(path, dpi=120)
    return path


def draw_curve(ax, c: Curve, colour: str, label: str, linestyle: str = "-", marker: str | None = "o") -> None:
    ax.fill_between(c.steps, c.low, c.high, color=colour, alpha=0.2, linewidth=0)
    ax.plot(c.steps, c.mean, color=colour, label=label, linestyle=linestyle, marker=marker, markersize=3)


def style_steps_axis(ax, task: str, ylabel: str | None = None) -> None:
    ax.set_xlabel("env steps per seed")
    ax.set_ylabel(ylabel or measure_label(task))
    ax.xaxis.set_major_formatter(EngFormatter(sep=""))
    ax.grid(alpha=0.3)


# ------------------------------------------------------------------------------------------------ Fig. 7


def fig7_curves(task_runs: dict[str, Run]) -> dict[str, Curve]:
    return {m: curve(task_runs[m].evaluation) for m in fig7_methods(task_runs) if not task_runs[m].evaluation.empty}


def draw_fig7_panel(ax, task: str, task_runs: dict[str, Run], curves: dict[str, Curve]) -> None:
    for method, c in curves.items():
        draw_curve(ax, c, method_colour(method), run_label(task_runs[method]))
    ax.set_title(TASK_TITLES.get(task, task))
    style_steps_axis(ax, task, f"evaluation: {measure_label(task)}")


def pooled_count(run: Run) -> int | str:
    """The `reset_states` column: how many reset states' runs a method's samples pool ('' for one run directory)."""
    return len(run.pooled) or ""


def fig7_csv(task_runs: dict[str, Run], curves: dict[str, Curve]) -> str:
    rows = [
        [m, int(s), _number(mean), _number(lo), _number(hi), c.n_seeds, pooled_count(task_runs[m])]
        for m, c in curves.items()
        for s, mean, lo, hi in zip(c.steps, c.mean, c.low, c.high)
    ]
    return csv_text(["method", "step", "mean", "low", "high", "n_seeds", "reset_states"], rows)


def write_fig7(by_task: dict[str, dict[str, Run]], out: Path) -> dict[str, list[str]]:
    """Per-task PNG and CSV, the combined PNG, and the final-values table; the file names per task ('' = all)."""
    curves = {task: fig7_curves(task_runs) for task, task_runs in by_task.items()}
    curves = {task: c for task, c in curves.items() if c}
    files: dict[str, list[str]] = {}
    for task, task_curves in curves.items():
        figure = new_figure(6.4, 4.4)
        ax = figure.add_subplot()
        draw_fig7_panel(ax, task, by_task[task], task_curves)
        ax.legend(fontsize="small")
        save(figure, out / f"fig7_{task}.png")
        (out / f"fig7_{task}.csv").write_text(fig7_csv(by_task[task], task_curves))
        files[task] = [f"fig7_{task}.png", f"fig7_{task}.csv"]
    if curves:
        figure = new_figure(4.8 * len(curves), 4.4)
        axes = figure.subplots(1, len(curves), squeeze=False)[0]
        for ax, (task, task_curves) in zip(axes, curves.items()):
            draw_fig7_panel(ax, task, by_task[task], task_curves)
        shown = {m for task_curves in curves.values() for m in task_curves}
        drawn = {task: by_task[task] for task in curves}
        handles = [Patch(color=method_colour(m), label=legend_label(m, drawn)) for m in fig7_methods(shown)]
        figure.legend(handles=handles, loc="outside lower center", ncols=min(len(handles), 6), fontsize="small")
        save(figure, out / "fig7.png")
        files[""] = ["fig7.png"]
    return files


def fig7_finals(by_task: dict[str, dict[str, Run]]) -> list[tuple[str, str, Run, Final | None]]:
    return [
        (task, m, task_runs[m], final_value(task_runs[m]))
        for task, task_runs in by_task.items()
        for m in fig7_methods(task_runs)
    ]


def samples_text(run: Run) -> str:
    seeds = str(run.evaluation.values.shape[0])
    return seeds if not run.pooled else f"{seeds} over {len(run.pooled)} reset states"


def last_evaluation(run: Run) -> int | None:
    return None if run.evaluation.empty else int(run.evaluation.steps[-1])


def last_evaluation_text(run: Run) -> str:
    step = last_evaluation(run)
    return f"`{run.path.name}/` {'none yet' if step is None else _steps(step)}"


def pooling_note(task: str, run: Run, final: Final | None) -> str:
    """What a pooled method's samples are and, where its reset states have run to different lengths,
    how far it is drawn."""
    note = f"{run_label(run)}, {task}: every seed of every reset state is one sample ({samples_text(run)})."
    if len({last_evaluation(p) for p in run.pooled}) > 1:
        drawn = "not drawn yet" if final is None else f"drawn up to {_steps(final.step)} env steps"
        note += (
            " Its reset states have run to different lengths (last evaluation: "
            f"{', '.join(last_evaluation_text(p) for p in run.pooled)}): {drawn}, the last evaluation they all have."
        )
    return note


def fig7_final_markdown(finals) -> str:
    rows = []
    for task, _, run, final in finals:
        name = run_label(run) + incomplete_mark(run)
        if final is None:
            rows.append([task, name, "–", "no evaluation yet", "–", samples_text(run)])
            continue
        ci = f"{_short(final.mean)} [{_short(final.low)}, {_short(final.high)}]"
        success = "–" if not np.isfinite(final.success) else f"{final.success:.0%}"
        rows.append([task, name, _steps(final.step), ci, success, samples_text(run)])
    header = ["task", "method", "env steps", f"final measure, mean [{CONFIDENCE:.0%} CI]", "success rate", "seeds"]
    notes = [pooling_note(task, run, final) for task, _, run, final in finals if run.pooled]
    return markdown_table(header, rows) + "".join(f"\n{note}\n" for note in notes)


def fig7_final_csv(finals) -> str:
    rows = [
        [task, method, final.step, _number(final.mean), _number(final.low), _number(final.high),
         _number(final.success), run.evaluation.values.shape[0], int(run.complete), pooled_count(run)]
        for task, method, run, final in finals
        if final is not None
    ]  # fmt: skip
    header = ["task", "method", "step", "mean", "low", "high", "success", "n_seeds", "complete", "reset_states"]
    return csv_text(header, rows)


# ------------------------------------------------------------------------------------------------ Fig. 4


def fig4_cells(task_runs: dict[str, Run]) -> list[Fig4Cell]:
    return [fig4_cell(m, task_runs.get(m)) for m in FIG4_CELL_NAMES]


def fig4_outcome_text(cell: Fig4Cell) -> str:
    if cell.run is None:
        return "no run"
    text = _steps(cell.steps) if cell.steps is not None else "not reached"
    return text + incomplete_mark(cell.run)


def fig4_markdown(cells: list[Fig4Cell]) -> str:
    rows = []
    for cell in cells:
        method = methods.METHODS[cell.method]
        steps_run = "–" if cell.run is None else _steps(cell.run.last_step)
        resets = "episodic" if method.resets == "episodic" else "reset-free"
        outcome = fig4_outcome_text(cell)
        lowest = "–" if cell.lowest is None else _short(cell.lowest)
        rows.append(
            [method.observation, method.forward.extrinsic, resets, outcome, lowest, steps_run, f"`{cell.method}`"]
        )
    header = ["observation", "reward", "resets", f"env steps to < {FIG4_THRESHOLD}", "lowest smoothed measure"]
    header += ["env steps run", "method"]
    return markdown_table(header, rows)


def fig4_csv(cells: list[Fig4Cell]) -> str:
    rows = [
        [cell.method, "" if cell.steps is None else cell.steps, cell.outcome, _number(cell.lowest),
         "" if cell.run is None else cell.run.last_step, "" if cell.run is None else int(cell.run.complete)]
        for cell in cells
    ]  # fmt: skip
    header = ["method", "steps_to_threshold", "outcome", "lowest_training_measure", "env_steps_run", "complete"]
    return csv_text(header, rows)


def draw_fig4(task: str, cells: list[Fig4Cell]) -> Figure:
    figure = new_figure(8.0, 4.6)
    ax = figure.add_subplot()
    top = max([c.run.last_step for c in cells if c.run is not None] + [1])
    for x, cell in enumerate(cells):
        colour = method_colour(cell.method)
        if cell.outcome == "reached":
            ax.bar(x, cell.steps, color=colour)
            ax.text(x, cell.steps, _steps(cell.steps), ha="center", va="bottom", fontsize="small")
        elif cell.outcome == "not reached":
            # The bar spans the steps the run had, hatched and hollow: the threshold lies beyond it.
            ax.bar(x, cell.run.last_step, facecolor="none", edgecolor=colour, hatch="//", linewidth=1.5)
            label = "not\nreached" + ("" if cell.lowest is None else f"\nlowest {_short(cell.lowest)}")
            label += "\n(incomplete)" if not cell.run.complete else ""
            ax.text(x, cell.run.last_step, label, ha="center", va="bottom", fontsize="small")
        else:
            ax.text(x, 0, "no run", ha="center", va="bottom", fontsize="small", color="grey")
    ax.set_xticks(range(len(cells)), [cell_label(methods.METHODS[c.method], "\n") for c in cells], fontsize="small")
    ax.set_ylim(0, top * 1.5)  # room for the labels above the bars and the legend above them
    ax.set_ylabel(f"env steps per seed to training measure < {FIG4_THRESHOLD}")
    ax.yaxis.set_major_formatter(EngFormatter(sep=""))
    ax.set_title(f"{TASK_TITLES.get(task, task)}: training-time {measure_label(task)}")
    legend = [
        Patch(facecolor="grey", label="reached (env steps)"),
        Patch(facecolor="none", edgecolor="grey", hatch="//", label="not reached (bar: env steps run)"),
    ]
    ax.legend(handles=legend, fontsize="small", loc="upper center", ncol=2)
    ax.grid(axis="y", alpha=0.3)
    return figure


def write_fig4(by_task: dict[str, dict[str, Run]], out: Path) -> dict[str, tuple[list[str], str]]:
    """Per task with a Fig. 4 cell: its file names and its Markdown table."""
    written = {}
    for task, task_runs in by_task.items():
        if not set(task_runs) & set(FIG4_CELL_NAMES):
            continue
        cells = fig4_cells(task_runs)
        table = fig4_markdown(cells)
        save(draw_fig4(task, cells), out / f"fig4_{task}.png")
        (out / f"fig4_{task}.csv").write_text(fig4_csv(cells))
        (out / f"fig4_{task}.md").write_text(table)
        written[task] = ([f"fig4_{task}.png", f"fig4_{task}.csv", f"fig4_{task}.md"], table)
    return written


# ------------------------------------------------------------------------------------------------ Fig. 5


def fig5_curves(run: Run) -> dict[str, Curve]:
    found = {}
    training = smoothed_training(run.training)
    if not training.empty:
        found["training"] = curve(thinned(training, MAX_CURVE_POINTS))
    if not run.evaluation.empty:
        found["evaluation"] = curve(run.evaluation)
    return found


def draw_fig5(task: str, method: str, curves: dict[str, Curve]) -> Figure:
    figure = new_figure(6.4, 4.4)
    ax = figure.add_subplot()
    colour = method_colour(method)
    if "training" in curves:
        label = f"training time (trailing mean of {SMOOTHING_WINDOW} cycles)"
        draw_curve(ax, curves["training"], colour, label, linestyle="--", marker=None)
    if "evaluation" in curves:
        draw_curve(ax, curves["evaluation"], colour, "evaluation (from the task's evaluation starts)")
    ax.set_title(f"{TASK_TITLES.get(task, task)}: {method_label(method)}")
    style_steps_axis(ax, task)
    ax.legend(fontsize="small")
    return figure


def fig5_csv(method: str, curves: dict[str, Curve]) -> str:
    rows = [
        [method, kind, int(s), _number(mean), _number(lo), _number(hi), c.n_seeds]
        for kind, c in curves.items()
        for s, mean, lo, hi in zip(c.steps, c.mean, c.low, c.high)
    ]
    return csv_text(["method", "measure", "step", "mean", "low", "high", "n_seeds"], rows)


def write_fig5(by_task: dict[str, dict[str, Run]], out: Path, preferred: str) -> dict[str, tuple[str, list[str]]]:
    """Per task with a method to show: the method and the file names."""
    written = {}
    for task, task_runs in by_task.items():
        method = choose_fig5_method(task_runs, preferred)
        curves = fig5_curves(task_runs[method]) if method else {}
        if not curves:
            continue
        save(draw_fig5(task, method, curves), out / f"fig5_{task}.png")
        (out / f"fig5_{task}.csv").write_text(fig5_csv(method, curves))
        written[task] = (method, [f"fig5_{task}.png", f"fig5_{task}.csv"])
    return written


# ------------------------------------------------------------------------------------------------ report


def run_directory_name(run: Run) -> str:
    return run.method if run.reset_goal is None else f"{run.method}/{reset_state_dir(run.reset_goal)}"


def runs_markdown(runs: list[Run]) -> str:
    """One row per run directory: a reset controller's reset states each have theirs."""
    rows = [
        [r.task, f"`{run_directory_name(r)}`", str(r.evaluation.values.shape[0] or r.training.values.shape[0]),
         _steps(r.last_step), status(r)]
        for r in in_figure_order(runs)
    ]  # fmt: skip
    return markdown_table(["task", "method", "seeds", "env steps so far", "status"], rows)


def report_markdown(sweep_dir: Path, runs, fig7_files, finals, fig4, fig5, prefix: str) -> str:
    """summary.md: every figure embedded and every table inlined; `prefix` leads from it to the figures."""
    parts = [f"# Sweep `{sweep_dir.name}`\n", runs_markdown(runs)]
    parts.append(
        f"\n## Fig. 7: evaluation measure\n\nMean over seeds (line) with its {CONFIDENCE:.0%} percentile-bootstrap "
        "interval over seeds (band), each seed's measure being its mean over the task's evaluation starts.\n"
    )
    if not fig7_files:
        parts.append("No Fig. 7 method has an evaluation yet.\n")
    if "" in fig7_files:
        parts.append(f"![Fig. 7, all tasks]({prefix}fig7.png)\n")
    for task, names in fig7_files.items():
        if task:
            png, data = names
            parts.append(f"### {TASK_TITLES.get(task, task)}\n\n![Fig. 7, {task}]({prefix}{png})\n")
            parts.append(f"Data: [{data}]({prefix}{data})\n")
    if finals:
        parts.append(f"### Final values (each run's last evaluation)\n\n{fig7_final_markdown(finals)}")
        parts.append(f"\nData: [fig7_final.csv]({prefix}fig7_final.csv)\n")
    parts.append(
        f"\n## Fig. 4: env steps until the training-time measure falls below {FIG4_THRESHOLD}\n\n"
        f"Training-time measure of the task policy, mean over seeds, trailing mean over {SMOOTHING_WINDOW} "
        "training records (cycles); the env steps are those at the end of the first window below the threshold.\n"
    )
    if not fig4:
        parts.append("No Fig. 4 cell (`sac_{state|pixels}_{true|vice}_{resets|reset_free}`) in this sweep.\n")
    for task, (names, table) in fig4.items():
        png, data, _ = names
        parts.append(f"### {TASK_TITLES.get(task, task)}\n\n![Fig. 4, {task}]({prefix}{png})\n\n{table}")
        parts.append(f"\nData: [{data}]({prefix}{data})\n")
    parts.append("\n## Fig. 5: training-time against evaluation measure, reset-free single goal\n")
    if not fig5:
        parts.append("No reset-free single-goal method with metrics in this sweep.\n")
    for task, (method, (png, data)) in fig5.items():
        parts.append(f"### {TASK_TITLES.get(task, task)}: `{method}`\n\n![Fig. 5, {task}]({prefix}{png})\n")
        parts.append(f"Data: [{data}]({prefix}{data})\n")
    return "\n".join(parts)


# ------------------------------------------------------------------------------------------------- main


def render(runs: list[Run], sweep_dir: Path, out: Path, prefix: str, preferred: str) -> tuple[list[str], str]:
    """Every figure and table into `out`; the file names and summary.md's text."""
    by_task = runs_by_task(method_runs(runs))
    fig7_files = write_fig7(by_task, out)
    finals = fig7_finals(by_task)
    names = [n for files in fig7_files.values() for n in files]
    if finals:
        (out / "fig7_final.md").write_text(fig7_final_markdown(finals))
        (out / "fig7_final.csv").write_text(fig7_final_csv(finals))
        names += ["fig7_final.md", "fig7_final.csv"]
    fig4 = write_fig4(by_task, out)
    fig5 = write_fig5(by_task, out, preferred)
    names += [n for files, _ in fig4.values() for n in files] + [n for _, files in fig5.values() for n in files]
    return names, report_markdown(sweep_dir, runs, fig7_files, finals, fig4, fig5, prefix)


def write_figures(sweep_dir, out_dir=None, fig5_method: str = "vice", progress: bool = False) -> list[Path]:
    """Draw the sweep's figures and tables; the paths written, summary.md last.

    Default: into `sweep_dir/figures/`, with `sweep_dir/summary.md`; with `out_dir`, all into it.
    Raises FiguresError, before writing anything, when the sweep cannot be read. `progress`: a bar
    of the runs read, then a line with the time the drawing took.
    """
    sweep_dir = Path(sweep_dir)
    runs = load_sweep(sweep_dir, progress)
    out = Path(out_dir) if out_dir is not None else sweep_dir / DEFAULT_OUT
    report = (out if out_dir is not None else sweep_dir) / REPORT_FILE
    if out.exists() and not out.is_dir():
        raise FiguresError(f"{out} exists and is not a directory")
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent))
    try:
        prefix = os.path.relpath(out, report.parent).replace(os.sep, "/") + "/"
        with timed("figures: drawing", progress):
            names, text = render(runs, sweep_dir, staging, "" if prefix == "./" else prefix, fig5_method)
        (staging / REPORT_FILE).write_text(text)
        out.mkdir(exist_ok=True)
        written = []
        for name in names:
            os.replace(staging / name, out / name)
            written.append(out / name)
        os.replace(staging / REPORT_FILE, report)
        written.append(report)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return written


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("sweep_dir", help="a sweep directory: <task>/<method>/ run directories")
    parser.add_argument("--out", help=f"where figures go (default: SWEEP_DIR/{DEFAULT_OUT}/)")
    parser.add_argument("--fig5-method", default="vice", help="the method of Fig. 5 (default: vice)")
    parser.add_argument("--no-progress", action="store_true")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        written = write_figures(args.sweep_dir, args.out, args.fig5_method, not args.no_progress)
    except (FiguresError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(f"{len(written) - 1} files in {written[0].parent if len(written) > 1 else '-'}; summary: {written[-1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
