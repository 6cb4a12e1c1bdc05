"""Fig. 4: env steps until each SAC cell's training-time measure first falls below `FIG4_THRESHOLD`.

As the paper's Fig. 4, the measure is the training performance: the task's measure at the end of each of
the task policy's turns (a training path's final value), mean over seeds, as a trailing mean over
`SMOOTHING_WINDOW` training records. A cell also shows the lowest value it reached, which ranks the
cells that never reach the threshold, and its last evaluation measure (from the task's evaluation
starts), which is Fig. 5's point: a reset-free cell can hold the object at the goal during training
without learning to bring it there from elsewhere. One bar chart, CSV and Markdown table per task with
a Fig. 4 cell.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from matplotlib.figure import Figure
from matplotlib.patches import Patch
from matplotlib.ticker import EngFormatter

from experiments.figures.drawing import (
    FIG4_CELL_NAMES,
    TASK_TITLES,
    cell_label,
    csv_number,
    csv_text,
    incomplete_mark,
    markdown_table,
    measure_label,
    method_colour,
    new_figure,
    save,
    short_number,
    steps_text,
)
from experiments.figures.runs import Run, lowest_smoothed, steps_to_threshold
from r3l_jax import methods

# The paper's Fig. 4 threshold on the free object's pose distance; other tasks' measures are compared to it as is.
FIG4_THRESHOLD = 0.15


@dataclasses.dataclass(frozen=True)
class Fig4Cell:
    method: str
    run: Run | None
    steps: int | None  # env steps to the threshold; None: not reached, not counted, or no run
    lowest: float | None = None  # the lowest smoothed training-time measure; None: no full window yet
    last_evaluation: float | None = None  # the last evaluation measure, mean over starts and seeds

    @property
    def outcome(self) -> str:
        if self.run is None:
            return "no run"
        if self.run.training.empty or self.run.training_starts_late:
            return "no training-time record"
        return "reached" if self.steps is not None else "not reached"


def fig4_cell(method: str, run: Run | None) -> Fig4Cell:
    if run is None:
        return Fig4Cell(method, run, None)
    last_evaluation = None if run.evaluation.empty else float(run.evaluation.values[:, -1].mean())
    if run.training.empty or run.training_starts_late:
        # A run resumed by a version that logs the measure lacks its start: where it first fell below is unknown.
        return Fig4Cell(method, run, None, last_evaluation=last_evaluation)
    measure = run.training.values.mean(axis=0)
    steps = steps_to_threshold(run.training.steps, measure, FIG4_THRESHOLD)
    return Fig4Cell(method, run, steps, lowest_smoothed(measure), last_evaluation)


def fig4_cells(task_runs: dict[str, Run]) -> list[Fig4Cell]:
    return [fig4_cell(m, task_runs.get(m)) for m in FIG4_CELL_NAMES]


def fig4_outcome_text(cell: Fig4Cell) -> str:
    if cell.outcome in ("no run", "no training-time record"):
        return cell.outcome
    text = steps_text(cell.steps) if cell.steps is not None else "not reached"
    return text + incomplete_mark(cell.run)


def fig4_markdown(cells: list[Fig4Cell]) -> str:
    rows = []
    for cell in cells:
        method = methods.METHODS[cell.method]
        steps_run = "–" if cell.run is None else steps_text(cell.run.last_step)
        resets = "episodic" if method.resets == "episodic" else "reset-free"
        outcome = fig4_outcome_text(cell)
        lowest, evaluation = ("–" if v is None else short_number(v) for v in (cell.lowest, cell.last_evaluation))
        rows.append(
            [method.observation, method.forward.extrinsic, resets, outcome, lowest, evaluation, steps_run]
            + [f"`{cell.method}`"]
        )
    header = ["observation", "reward", "resets", f"env steps to < {FIG4_THRESHOLD}", "lowest smoothed measure"]
    header += ["last evaluation measure", "env steps run", "method"]
    return markdown_table(header, rows)


def fig4_csv(cells: list[Fig4Cell]) -> str:
    rows = [
        [cell.method, "" if cell.steps is None else cell.steps, cell.outcome, csv_number(cell.lowest),
         csv_number(cell.last_evaluation), "" if cell.run is None else cell.run.last_step,
         "" if cell.run is None else int(cell.run.complete)]
        for cell in cells
    ]  # fmt: skip
    header = ["method", "steps_to_threshold", "outcome", "lowest_training_measure", "last_evaluation_measure"]
    header += ["env_steps_run", "complete"]
    return csv_text(header, rows)


def draw_fig4(task: str, cells: list[Fig4Cell]) -> Figure:
    figure = new_figure(8.0, 4.6)
    ax = figure.add_subplot()
    top = max([c.run.last_step for c in cells if c.run is not None] + [1])
    for x, cell in enumerate(cells):
        colour = method_colour(cell.method)
        if cell.outcome == "reached":
            ax.bar(x, cell.steps, color=colour)
            ax.text(x, cell.steps, steps_text(cell.steps), ha="center", va="bottom", fontsize="small")
        elif cell.outcome == "not reached":
            # The bar spans the steps the run had, hatched and hollow: the threshold lies beyond it.
            ax.bar(x, cell.run.last_step, facecolor="none", edgecolor=colour, hatch="//", linewidth=1.5)
            label = "not\nreached" + ("" if cell.lowest is None else f"\nlowest {short_number(cell.lowest)}")
            label += "\n(incomplete)" if not cell.run.complete else ""
            ax.text(x, cell.run.last_step, label, ha="center", va="bottom", fontsize="small")
        else:
            ax.text(x, 0, cell.outcome.replace(" ", "\n"), ha="center", va="bottom", fontsize="small", color="grey")
    ax.set_xticks(range(len(cells)), [cell_label(methods.METHODS[c.method], "\n") for c in cells], fontsize="small")
    ax.set_ylim(0, top * 1.5)  # room for the labels above the bars and the legend above them
    ax.set_ylabel(f"env steps per seed to training-time measure < {FIG4_THRESHOLD}")
    ax.yaxis.set_major_formatter(EngFormatter(sep=""))
    ax.set_title(f"{TASK_TITLES.get(task, task)}: training-time {measure_label(task)},\nat the end of each turn")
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
