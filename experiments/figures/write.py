"""Every figure and table of a sweep, and its summary.md, written into place at once.

Nothing is written unless every run reads cleanly; figures are drawn in a temporary directory
beside the output directory and then moved into place.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from experiments.figures.fig4 import write_fig4
from experiments.figures.fig5 import write_fig5
from experiments.figures.fig7 import fig7_finals, write_fig7, write_fig7_finals
from experiments.figures.runs import FiguresError, Run, load_sweep, method_runs, runs_by_task
from experiments.figures.summary import report_markdown
from r3l_jax.run_log import timed

REPORT_FILE = "summary.md"
DEFAULT_OUT = "figures"


def render(runs: list[Run], sweep_dir: Path, out: Path, prefix: str, preferred: str) -> tuple[list[str], str]:
    """Every figure and table into `out`; the file names and summary.md's text."""
    by_task = runs_by_task(method_runs(runs))
    fig7_files = write_fig7(by_task, out)
    finals = fig7_finals(by_task)
    names = [n for files in fig7_files.values() for n in files] + write_fig7_finals(finals, out)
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
