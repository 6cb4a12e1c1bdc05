"""Fig. 5: the training-time against the evaluation measure of one reset-free single-goal method.

Per task, `vice` (or the method `--fig5-method` names) where it ran, else the first reset-free
single-goal method that did: a figure and a CSV where that method has metrics. The training measure
(the task's measure at the end of each turn, `runs.TRAIN_MEASURE`) is each seed's trailing mean over
`SMOOTHING_WINDOW` cycles, thinned to at most `MAX_CURVE_POINTS` points.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from experiments.figures.drawing import (
    TASK_TITLES,
    csv_number,
    csv_text,
    draw_curve,
    method_colour,
    method_label,
    new_figure,
    save,
    style_steps_axis,
)
from experiments.figures.runs import SMOOTHING_WINDOW, Curve, Run, Series, curve, smoothed_training
from r3l_jax import methods

# Fig. 5's training curve is thinned to at most this many points: a paper-length run has ~20 000 cycles.
MAX_CURVE_POINTS = 400


def is_reset_free_single_goal(name: str) -> bool:
    method = methods.METHODS.get(name)
    return method is not None and method.second is None and method.resets == "none"


def choose_fig5_method(present, preferred: str) -> str | None:
    """`preferred` where it ran, else the first reset-free single-goal method that did."""
    if preferred in present:
        return preferred
    return next((m for m in methods.METHODS if m in present and is_reset_free_single_goal(m)), None)


def thinned(series: Series, max_points: int) -> Series:
    keep = np.unique(np.linspace(0, series.steps.size - 1, min(max_points, series.steps.size)).round().astype(int))
    return Series(series.steps[keep], series.values[:, keep])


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
        [method, kind, int(s), csv_number(mean), csv_number(lo), csv_number(hi), c.n_seeds]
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
