"""Run metrics: JSONL/CSV round trip, resume truncation, damaged lines, CSV header growth, optional TensorBoard."""

import csv
import io
import logging
import sys
import types

import jax.numpy as jnp
import numpy as np
import pytest

from r3l_jax import run_log


@pytest.fixture(autouse=True)
def no_tensorboard(monkeypatch):
    """Tests run as if neither TensorBoard writer were installed (None in sys.modules fails the import)."""
    monkeypatch.setitem(sys.modules, "tensorboardX", None)
    monkeypatch.setitem(sys.modules, "torch", None)


def read_csv(run_dir):
    with open(run_dir / run_log.CSV, newline="") as f:
        return list(csv.DictReader(f))


def test_records_round_trip(tmp_path):
    with run_log.MetricsWriter(tmp_path) as writer:
        writer.write(0, {"loss": 0.5, "alpha": np.float32(0.25), "count": jnp.int32(3)})
        writer.write(10, {"loss": jnp.float32(0.125), "alpha": float("nan"), "count": np.inf})
    assert run_log.read_metrics(tmp_path) == [
        {"step": 0, "alpha": 0.25, "count": 3.0, "loss": 0.5},
        {"step": 10, "alpha": None, "count": None, "loss": 0.125},
    ]
    rows = read_csv(tmp_path)
    assert list(rows[0]) == ["step", "alpha", "count", "loss"]
    assert rows[1] == {"step": "10", "alpha": "", "count": "", "loss": "0.125"}
    with pytest.raises(FileExistsError):
        run_log.MetricsWriter(tmp_path)


def test_bad_values_are_refused(tmp_path):
    with run_log.MetricsWriter(tmp_path) as writer:
        with pytest.raises(TypeError, match="'v'"):
            writer.write(0, {"v": np.zeros(2)})
        with pytest.raises(ValueError, match="step"):
            writer.write(0, {"step": 1.0})


def test_new_metric_names_widen_the_csv(tmp_path):
    with run_log.MetricsWriter(tmp_path) as writer:
        writer.write(1, {"b": 1.0})
        writer.write(2, {"b": 2.0, "a": 3.0})
        writer.write(3, {"b": 4.0})
    assert read_csv(tmp_path) == [
        {"step": "1", "a": "", "b": "1.0"},
        {"step": "2", "a": "3.0", "b": "2.0"},
        {"step": "3", "a": "", "b": "4.0"},
    ]


def test_resume_truncates_after_the_checkpoint_step(tmp_path):
    with run_log.MetricsWriter(tmp_path) as writer:
        for step in range(0, 50, 10):
            writer.write(step, {"x": float(step)})
    with open(tmp_path / run_log.JSONL, "a") as f:
        f.write('{"step": 50, "x"')  # the crash cut this write short
    with run_log.MetricsWriter(tmp_path, resume=True, truncate_after=20) as writer:
        writer.write(30, {"x": -1.0})
    assert [(r["step"], r["x"]) for r in run_log.read_metrics(tmp_path)] == [
        (0, 0.0),
        (10, 10.0),
        (20, 20.0),
        (30, -1.0),
    ]
    assert [r["step"] for r in read_csv(tmp_path)] == ["0", "10", "20", "30"]
    with run_log.MetricsWriter(tmp_path, resume=True) as writer:  # None keeps every record
        writer.write(40, {"x": 0.0})
    assert [r["step"] for r in run_log.read_metrics(tmp_path)] == [0, 10, 20, 30, 40]


def test_truncated_last_line_is_dropped_and_corrupt_middle_line_raises(tmp_path):
    path = tmp_path / run_log.JSONL
    path.write_text('{"step": 1, "x": 1.0}\n{"step": 2, "x": 2.0}\n{"step": 3, "x": 3')
    assert [r["step"] for r in run_log.read_metrics(tmp_path)] == [1, 2]
    path.write_text('{"step": 1, "x": 1.0}\n{"step": 2, "x\n{"step": 3, "x": 3.0}\n')
    with pytest.raises(ValueError, match=r"metrics\.jsonl:2: corrupt"):
        run_log.read_metrics(tmp_path)
    with pytest.raises(ValueError, match=r"metrics\.jsonl:2"):
        run_log.MetricsWriter(tmp_path, resume=True)
    assert run_log.read_metrics(tmp_path / "elsewhere") == []


def test_tensorboard_skipped_when_not_installed(tmp_path, caplog):
    with caplog.at_level(logging.INFO, logger="r3l_jax.run_log"):
        with run_log.MetricsWriter(tmp_path) as writer:
            writer.write(0, {"x": 1.0})
    assert writer._tensorboard is None
    assert "TensorBoard scalars skipped" in caplog.text
    assert not (tmp_path / run_log.TENSORBOARD).exists()


def test_tensorboard_gets_scalars_and_purge_step(tmp_path, monkeypatch):
    calls = []

    class FakeWriter:
        def __init__(self, log_dir, purge_step=None):
            calls.append(("open", log_dir, purge_step))

        def add_scalar(self, tag, value, global_step):
            calls.append((tag, value, global_step))

        def close(self):
            calls.append(("close",))

    monkeypatch.setitem(sys.modules, "tensorboardX", types.SimpleNamespace(SummaryWriter=FakeWriter))
    run_log.MetricsWriter(tmp_path).close()
    with run_log.MetricsWriter(tmp_path, resume=True, truncate_after=7) as writer:
        writer.write(8, {"x": 2.0, "y": float("nan")})
    assert calls[-3:] == [("open", str(tmp_path / "tensorboard"), 8), ("x", 2.0, 8), ("close",)]


def test_progress_shows_rate_and_counts_from_initial():
    out = io.StringIO()
    with run_log.Progress(1000, initial=100, file=out) as progress:
        progress.update(50, loss=jnp.float32(0.5), phase="collect")
    assert progress.n == 150
    text = out.getvalue()
    assert "150/1.00k" in text and "step/s" in text and "loss=0.5" in text and "phase=collect" in text
    quiet = run_log.Progress(10, disable=True)
    quiet.update(3)
    quiet.close()
    assert quiet.n == 3


class Terminal(io.StringIO):
    """A stderr that says it is a terminal."""

    def isatty(self):
        return True


def test_bars_show_on_a_terminal_only_and_never_with_no_progress(monkeypatch):
    for stream, show, drawn in ((Terminal(), True, True), (io.StringIO(), True, False), (Terminal(), False, False)):
        monkeypatch.setattr(sys, "stderr", stream)
        with run_log.bar(4, "examples", "example", show) as bar:
            bar.update(4)
        assert ("examples: 100%" in stream.getvalue()) == drawn


def test_a_stage_with_no_count_gets_a_line_then_its_time_and_a_first_call_alone_is_timed(monkeypatch):
    err = io.StringIO()  # not a terminal: the lines stay, as in a log
    monkeypatch.setattr(sys, "stderr", err)
    calls = []
    double = run_log.timed_first_call(lambda x: calls.append(x) or jnp.asarray(2 * x), "compiling the cycle", True)
    assert double(1) == 2 and double(2) == 4 and calls == [1, 2]
    lines = err.getvalue().splitlines()
    assert lines[0] == "compiling the cycle ..." and lines[1].startswith("compiling the cycle: ")
    assert lines[1].endswith(" s") and len(lines) == 2
    with run_log.timed("drawing", False):
        pass
    assert len(err.getvalue().splitlines()) == 2
