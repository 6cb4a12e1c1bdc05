"""summary.md of a sweep: its run directories, then every figure embedded and every table inlined."""

from __future__ import annotations

from pathlib import Path

from experiments.figures.drawing import TASK_TITLES, markdown_table, status, steps_text
from experiments.figures.fig4 import FIG4_THRESHOLD
from experiments.figures.fig7 import fig7_final_markdown
from experiments.figures.runs import CONFIDENCE, SMOOTHING_WINDOW, Run, in_figure_order, reset_state_dir


def run_directory_name(run: Run) -> str:
    return run.method if run.reset_goal is None else f"{run.method}/{reset_state_dir(run.reset_goal)}"


def runs_markdown(runs: list[Run]) -> str:
    """One row per run directory: a reset controller's reset states each have theirs."""
    rows = [
        [r.task, f"`{run_directory_name(r)}`", str(r.evaluation.values.shape[0] or r.training.values.shape[0]),
         steps_text(r.last_step), status(r)]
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
        "The task's measure at the end of each of the task policy's turns, mean over seeds, as a trailing mean "
        f"over {SMOOTHING_WINDOW} training records; the env steps are those ending the first window below the "
        "threshold. The last evaluation measure (from the task's evaluation starts) stands beside it.\n"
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
