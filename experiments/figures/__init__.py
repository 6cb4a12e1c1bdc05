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

- `runs`: the sweep's runs read and pooled, and the statistics the figures share (bootstrap
  intervals over seeds, trailing means).
- `drawing`: the labels, colours, number formats and canvas every figure and table shares.
- `fig7`: evaluation measure against env steps per seed, one line per method: the mean over seeds
  with a 95 % percentile-bootstrap band; the final values (each run's last evaluation) as a table.
- `fig4`: env steps until the training-time measure of the task policy (the task's measure at the end
  of each of its turns, mean over seeds, smoothed) first falls below `FIG4_THRESHOLD`, per SAC cell,
  the lowest value it reached (it ranks cells that never reach the threshold) and the last evaluation.
- `fig5`: training-time against evaluation measure of one reset-free single-goal method (`vice`).
- `summary`: summary.md, every figure embedded and every table inlined.
- `write`: all of it written at once; nothing is written unless every run reads cleanly.
"""

from experiments.figures.runs import FiguresError
from experiments.figures.write import DEFAULT_OUT, REPORT_FILE, write_figures

__all__ = ["DEFAULT_OUT", "REPORT_FILE", "FiguresError", "write_figures"]
