"""Fig. 7: the evaluation measure against env steps per seed, one line per method, and its final values.

Each line is the mean over seeds with a 95 % percentile-bootstrap band; a panel per task, each also
drawn alone. The final values (each run's last evaluation) are a table: a pooled reset controller's
row says what its samples are and, where its reset states have run to different lengths, how far it
is drawn.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from matplotlib.patches import Patch

from experiments.figures.drawing import (
    FIG4_CELL_NAMES,
    TASK_TITLES,
    csv_number,
    csv_text,
    draw_curve,
    incomplete_mark,
    markdown_table,
    measure_label,
    method_colour,
    method_label,
    new_figure,
    reset_states_text,
    run_label,
    save,
    short_number,
    steps_text,
    style_steps_axis,
)
from experiments.figures.runs import CONFIDENCE, Curve, Run, bootstrap_ci, curve
from r3l_jax import methods


def fig7_methods(present) -> list[str]:
    """Fig. 7's methods in the paper's order, then any other non-Fig.-4 method (e.g. the oracle)."""
    present = set(present) - set(FIG4_CELL_NAMES)
    return [m for m in methods.FIG7_METHODS if m in present] + sorted(present - set(methods.FIG7_METHODS))


def legend_label(method: str, by_task: dict[str, dict[str, Run]]) -> str:
    """A method's label in the figure of every task, naming the tasks where it pools reset states."""
    notes = [
        f"{task.replace('_', ' ')}: {text}"
        for task, task_runs in by_task.items()
        if method in task_runs and (text := reset_states_text(task_runs[method]))
    ]
    return method_label(method) + (f" ({'; '.join(notes)})" if notes else "")


# ------------------------------------------------------------------------------------------------ curves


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
        [m, int(s), csv_number(mean), csv_number(lo), csv_number(hi), c.n_seeds, pooled_count(task_runs[m])]
        for m, c in curves.items()
        for s, mean, lo, hi in zip(c.steps, c.mean, c.low, c.high)
    ]
    return csv_text(["method", "step", "mean", "low", "high", "n_seeds", "reset_states"], rows)


def write_fig7(by_task: dict[str, dict[str, Run]], out: Path) -> dict[str, list[str]]:
    """Per-task PNG and CSV and the combined PNG; the file names per task ('' = all)."""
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


# ------------------------------------------------------------------------------------------------ finals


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
    return f"`{run.path.name}/` {'none yet' if step is None else steps_text(step)}"


def pooling_note(task: str, run: Run, final: Final | None) -> str:
    """What a pooled method's samples are and, where its reset states have run to different lengths,
    how far it is drawn."""
    note = f"{run_label(run)}, {task}: every seed of every reset state is one sample ({samples_text(run)})."
    if len({last_evaluation(p) for p in run.pooled}) > 1:
        drawn = "not drawn yet" if final is None else f"drawn up to {steps_text(final.step)} env steps"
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
        ci = f"{short_number(final.mean)} [{short_number(final.low)}, {short_number(final.high)}]"
        success = "–" if not np.isfinite(final.success) else f"{final.success:.0%}"
        rows.append([task, name, steps_text(final.step), ci, success, samples_text(run)])
    header = ["task", "method", "env steps", f"final measure, mean [{CONFIDENCE:.0%} CI]", "success rate", "seeds"]
    notes = [pooling_note(task, run, final) for task, _, run, final in finals if run.pooled]
    return markdown_table(header, rows) + "".join(f"\n{note}\n" for note in notes)


def fig7_final_csv(finals) -> str:
    rows = [
        [task, method, final.step, csv_number(final.mean), csv_number(final.low), csv_number(final.high),
         csv_number(final.success), run.evaluation.values.shape[0], int(run.complete), pooled_count(run)]
        for task, method, run, final in finals
        if final is not None
    ]  # fmt: skip
    header = ["task", "method", "step", "mean", "low", "high", "success", "n_seeds", "complete", "reset_states"]
    return csv_text(header, rows)


def write_fig7_finals(finals, out: Path) -> list[str]:
    """The final-values table as Markdown and CSV; the file names ([] where the sweep has no Fig. 7 method)."""
    if not finals:
        return []
    (out / "fig7_final.md").write_text(fig7_final_markdown(finals))
    (out / "fig7_final.csv").write_text(fig7_final_csv(finals))
    return ["fig7_final.md", "fig7_final.csv"]
