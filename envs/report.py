"""How the env diagnostics (`envs.drift`, `envs.recover`) print and save their rows."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from typing import Any


def markdown_table(rows: list[dict], cell: Callable[[str, Any], str]) -> str:
    """Rows of the same keys as a markdown table; `cell(column, value)` writes each cell."""
    names = list(rows[0])
    lines = ["| " + " | ".join(names) + " |", "|" + "---|" * len(names)]
    lines += ["| " + " | ".join(cell(name, row[name]) for name in names) + " |" for row in rows]
    return "\n".join(lines)


def report(title: str, rows: list[dict], cell: Callable[[str, Any], str], args: argparse.Namespace) -> None:
    """Print `title` and the table; with `args.out`, also write the arguments and rows as JSON there."""
    print(title)
    print(markdown_table(rows, cell))
    if args.out:
        args.out.write_text(json.dumps({"args": vars(args) | {"out": str(args.out)}, "rows": rows}, indent=1))
