"""Metrics of a training run: `metrics.jsonl`, `metrics.csv` and TensorBoard scalars in its run directory.

`metrics.jsonl` is the record of truth: one JSON object a line, `{"step": int, <name>: float | null}`,
non-finite values as null. `metrics.csv` is derived from it: its columns are `step` and then every
metric name seen so far, sorted; a record that brings a new name rewrites the CSV from the JSONL with
the wider header (rare: when e.g. evaluation metrics first appear), so every row always has every
column, empty where a record lacks it or the value is non-finite. Finite values also go to TensorBoard
under `run_dir/tensorboard/` when `tensorboardX` (the `tensorboard` extra) or `torch.utils.tensorboard`
is importable; otherwise that is skipped with one info log line.
"""

from __future__ import annotations

import collections
import contextlib
import csv
import io
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

JSONL = "metrics.jsonl"
CSV = "metrics.csv"
TENSORBOARD = "tensorboard"

logger = logging.getLogger(__name__)


def show_messages() -> None:
    """Print the project's INFO messages (e.g. "VAE pretrained") bare on the current stderr, and
    the libraries' warnings only.

    `force`: importing orbax has already configured the root logger (so a plain `basicConfig` does
    nothing), and a second `main` in one process must write to the stderr of that moment.
    """
    logging.basicConfig(format="%(message)s", stream=sys.stderr, force=True)
    logging.getLogger("r3l_jax").setLevel(logging.INFO)


def _parse_record(line: bytes):
    record = json.loads(line.decode("utf-8"))
    if not isinstance(record, dict) or type(record.get("step")) is not int:
        raise ValueError('not a JSON object with an integer "step"')
    return record


def _read_records(path: Path) -> tuple[list[dict], tuple[int, Exception] | None]:
    """Every record of `path` in order ([] when there is no file), and (number, error) of its final
    line when that is unreadable: a write cut short by a crash. An unreadable earlier line raises
    ValueError naming the file and line."""
    if not path.exists():
        return [], None
    lines = path.read_bytes().split(b"\n")
    if lines[-1] == b"":
        lines.pop()
    records = []
    for number, line in enumerate(lines, start=1):
        try:
            records.append(_parse_record(line))
        except (ValueError, UnicodeDecodeError) as e:
            if number == len(lines):
                return records, (number, e)
            raise ValueError(f"{path}:{number}: corrupt metrics record ({e}): {line[:200]!r}") from e
    return records, None


def read_metrics(run_dir) -> list[dict]:
    """Every record of `run_dir/metrics.jsonl` in order ([] when there is no file).

    An unreadable final line is a write cut short by a crash and is dropped; an unreadable earlier
    line raises ValueError naming the file and line.
    """
    path = Path(run_dir) / JSONL
    records, cut = _read_records(path)
    if cut is not None:
        logger.warning("%s: dropping line %d, cut short (%s)", path, *cut)
    return records


def _listed(steps: list[int]) -> str:
    """'step 10' or 'steps 0, 10, 20': the first five of a longer list, with its length."""
    if len(steps) == 1:
        return f"step {steps[0]}"
    more = f", ... ({len(steps)} in all)" if len(steps) > 5 else ""
    return "steps " + ", ".join(map(str, steps[:5])) + more


def log_problem(run_dir, steps: Sequence[int]) -> str | None:
    """What keeps `run_dir/metrics.jsonl` from being the log of a run that recorded `steps` (ascending)
    and may have gone on after the last of them, or None: its records up to that step must be those
    steps, each once, in order. A final line cut short is a crash's and harmless unless a record is
    missing, which it may have held."""
    path = Path(run_dir) / JSONL
    try:
        records, cut = _read_records(path)
    except ValueError as error:
        return str(error)
    logged = [r["step"] for r in records if r["step"] <= steps[-1]]
    if logged == list(steps):
        return None
    counts = collections.Counter(logged)
    missing = sorted(set(steps) - set(counts))
    repeated = sorted(step for step, count in counts.items() if count > 1)
    foreign = sorted(set(counts) - set(steps))
    problems = [f"no record of {_listed(missing)}"] if missing else []
    problems += [f"more than one record of {_listed(repeated)}"] if repeated else []
    problems += [f"records of {_listed(foreign)}, at which no cycle ends"] if foreign else []
    problems = problems or ["records out of order"]
    if cut is not None:
        problems.append(f"line {cut[0]} is cut short")
    return f"{path}: " + "; ".join(problems)


def _columns(records: list[dict]) -> list[str]:
    return ["step"] + sorted({k for r in records for k in r} - {"step"})


@contextlib.contextmanager
def named_in_errors(path):
    """Re-raise an OSError that names no file (those of a write, a flush or a close: a full disk) as
    one naming `path`, so that the message says which file failed."""
    try:
        yield
    except OSError as error:
        if error.filename is not None:
            raise
        raise OSError(error.errno, error.strerror or str(error), str(path)) from error


def replace_file(path: Path, text: str) -> None:
    """Write `text` to `path` through a temporary file and a rename, so a crash or a failed write
    keeps the old file or the new; an OSError names `path`."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w", newline="") as f:
            f.write(text)
        os.replace(tmp, path)
    except OSError as error:
        tmp.unlink(missing_ok=True)
        raise OSError(error.errno, error.strerror or str(error), str(path)) from error


def _jsonl_text(records: list[dict]) -> str:
    return "".join(json.dumps(r, allow_nan=False) + "\n" for r in records)


def _csv_row(columns: list[str], record: dict) -> dict:
    return {c: record.get(c) for c in columns}


def _write_csv(path: Path, columns: list[str], records: list[dict]) -> None:
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, columns)
    writer.writeheader()
    writer.writerows(_csv_row(columns, r) for r in records)
    replace_file(path, text.getvalue())


def _to_float(name: str, value) -> float:
    array = np.asarray(value)
    if array.ndim != 0 or array.dtype.kind not in "biuf":
        raise TypeError(f"metric {name!r} must be a real scalar, got {type(value).__name__} {array.dtype}{array.shape}")
    return float(array)


def _open_tensorboard(log_dir: Path, purge_step: int | None):
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            logger.info("TensorBoard scalars skipped: neither tensorboardX nor torch.utils.tensorboard is installed")
            return None
    # purge_step hides events at or after it from an earlier attempt, as the JSONL truncation does.
    return SummaryWriter(str(log_dir), purge_step=purge_step)


class MetricsWriter:
    """Appends metric records of one run to `run_dir/metrics.jsonl`, `metrics.csv` and TensorBoard.

    A new run (`resume=False`) refuses a run directory that already holds metrics. `resume=True`
    continues one: when `truncate_after` is a step S (the checkpoint resumed from), records with
    step > S, written after that checkpoint before the crash, are dropped from JSONL and CSV (all of
    them for S = -1: a run that starts again from step 0); with None every complete record is kept.
    A line cut short by the crash is dropped either way. A failed write raises OSError naming the file.
    """

    def __init__(self, run_dir, resume: bool = False, truncate_after: int | None = None, tensorboard: bool = True):
        if truncate_after is not None and not resume:
            raise ValueError("truncate_after needs resume=True")
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._jsonl_path = self.run_dir / JSONL
        self._csv_path = self.run_dir / CSV
        if resume:
            records = read_metrics(self.run_dir)
            if truncate_after is not None:
                records = [r for r in records if r["step"] <= truncate_after]
        elif self._jsonl_path.exists() and self._jsonl_path.stat().st_size > 0:
            raise FileExistsError(f"{self._jsonl_path} exists: pass resume=True, or use a new run directory")
        else:
            records = []
        replace_file(self._jsonl_path, _jsonl_text(records))
        self._columns = _columns(records)
        _write_csv(self._csv_path, self._columns, records)
        self._jsonl = open(self._jsonl_path, "a")
        self._csv = open(self._csv_path, "a", newline="")
        purge_step = None if truncate_after is None else truncate_after + 1
        self._tensorboard = _open_tensorboard(self.run_dir / TENSORBOARD, purge_step) if tensorboard else None

    def write(self, step: int, metrics: dict) -> None:
        """One record; values are Python, NumPy or JAX real scalars, non-finite ones stored as null."""
        if "step" in metrics:
            raise ValueError('"step" is the record\'s own key, not a metric name')
        values = {name: _to_float(name, v) for name, v in jax.device_get(dict(metrics)).items()}
        record = {"step": int(step)} | {k: (v if math.isfinite(v) else None) for k, v in sorted(values.items())}
        # One write call a line, flushed, so a crash can cut at most the last line short.
        with named_in_errors(self._jsonl_path):
            self._jsonl.write(json.dumps(record, allow_nan=False) + "\n")
            self._jsonl.flush()
        with named_in_errors(self._csv_path):
            if set(record) - set(self._columns):
                self._columns = _columns([{c: None for c in self._columns}, record])
                self._csv.close()
                _write_csv(self._csv_path, self._columns, read_metrics(self.run_dir))
                self._csv = open(self._csv_path, "a", newline="")
            else:
                csv.DictWriter(self._csv, self._columns).writerow(_csv_row(self._columns, record))
                self._csv.flush()
        if self._tensorboard is not None:
            # Non-finite values are left out: tensorboardX prints a warning line for every one.
            for name, value in values.items():
                if math.isfinite(value):
                    self._tensorboard.add_scalar(name, value, global_step=int(step))

    def close(self) -> None:
        # Every file is closed even when one fails (on a full disk each flush does).
        with contextlib.ExitStack() as closing:
            closing.callback(_close, self._jsonl, self._jsonl_path)
            closing.callback(_close, self._csv, self._csv_path)
            if self._tensorboard is not None:
                closing.callback(self._tensorboard.close)
                self._tensorboard = None

    def __enter__(self) -> MetricsWriter:
        return self

    def __exit__(self, exc_type, *exc_info) -> None:
        if exc_type is None:
            self.close()
        else:  # the error that ended the run is the one to report, not the closing flush it fails again
            with contextlib.suppress(OSError):
                self.close()


def _close(file, path: Path) -> None:
    with named_in_errors(path):
        file.close()


def shown(show: bool) -> bool | None:
    """tqdm's `disable` for a bar wanted when `show`: None, with which tqdm draws the bar only where its
    stream is a terminal, so that a log file gets none of its redrawn lines."""
    return None if show else True


def bar(total: int, desc: str, unit: str, show: bool) -> tqdm:
    """A bar of a stage with a count (`shown`)."""
    return tqdm(total=total, desc=desc, unit=unit, dynamic_ncols=True, mininterval=1.0, disable=shown(show))


@contextlib.contextmanager
def timed(what: str, show: bool):
    """For a stage with no count to show (a first compile): a line saying `what` is under way, then
    one with how long it took. Lines, not a bar, so they stay in a log too; through `tqdm.write`, so
    that a bar on the terminal stays whole."""
    if show:
        tqdm.write(f"{what} ...", file=sys.stderr)
    start = time.perf_counter()
    yield
    if show:
        tqdm.write(f"{what}: {time.perf_counter() - start:.1f} s", file=sys.stderr)


def timed_first_call(fn: Callable, what: str, show: bool) -> Callable:
    """`fn`, its first call (the one that compiles it) `timed` up to its results' being ready."""
    called = False

    def call(*args):
        nonlocal called
        if called:
            return fn(*args)
        called = True
        with timed(what, show):
            return jax.block_until_ready(fn(*args))

    return call


class Progress:
    """One-line progress of a run: env steps done of `total_steps`, env steps/s and ETA (tqdm).

    The rate counts only steps of this process (from `initial`), so a resumed run's ETA is right.
    `disable` is tqdm's (`shown` gives it).
    """

    def __init__(self, total_steps: int, initial: int = 0, disable: bool | None = False, file=None):
        self.n = int(initial)
        self._bar = tqdm(
            total=total_steps,
            initial=initial,
            desc="env steps",
            unit="step",
            unit_scale=True,
            dynamic_ncols=True,
            mininterval=1.0,
            disable=disable,
            file=file,
        )

    def update(self, n_steps: int, **postfix) -> None:
        """Add `n_steps` env steps; `postfix` (e.g. return=..., alpha=...) is shown after the rate."""
        if postfix:
            shown = {k: v if isinstance(v, str) else _to_float(k, v) for k, v in jax.device_get(postfix).items()}
            self._bar.set_postfix(shown, refresh=False)
        self._bar.update(int(n_steps))
        self.n += int(n_steps)

    def close(self) -> None:
        self._bar.close()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()
