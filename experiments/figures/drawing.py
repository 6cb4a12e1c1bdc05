"""What every figure and table of a sweep shares: names, colours, number formats, the canvas.

One colour and one label per method across all figures, the axis of env steps, CSV and Markdown
text, and figures drawn into memory with the Agg canvas (no display).
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import EngFormatter

from experiments.figures.runs import Curve, Run, reset_state_count
from r3l_jax import methods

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
    "r3l_state": "R3L from the true state",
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
    "r3l_state": "#ff9896",
}
_FALLBACK_COLOURS = ("#393b79", "#637939", "#8c6d31", "#843c39", "#7b4173", "#3182bd", "#31a354", "#756bb1")
FIG4_CELL_NAMES = tuple(cell.name for cell in methods.FIG4_CELLS)


# ------------------------------------------------------------------------------------------------ labels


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


def cell_label(method: methods.Method, sep: str) -> str:
    resets = "resets" if method.resets == "episodic" else "reset-free"
    return sep.join((method.observation, f"{method.forward.extrinsic} reward", resets))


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


def measure_label(task: str) -> str:
    return MEASURE_LABELS.get(task, "evaluation measure")


def status(run: Run) -> str:
    return "complete" if run.complete else "incomplete"


def incomplete_mark(run: Run) -> str:
    return "" if run.complete else " (incomplete)"


# -------------------------------------------------------------------------------------------------- text


def csv_number(x) -> str:
    return "" if x is None or not np.isfinite(x) else f"{float(x):.6g}"


def short_number(x: float) -> str:
    return "–" if not np.isfinite(x) else f"{x:.3g}"


def steps_text(x: int) -> str:
    return f"{x:,}"


def csv_text(header: list[str], rows: list[list]) -> str:
    text = io.StringIO(newline="")
    writer = csv.writer(text)
    writer.writerow(header)
    writer.writerows(rows)
    return text.getvalue()


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]) + "\n"


# ----------------------------------------------------------------------------------------------- figures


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
