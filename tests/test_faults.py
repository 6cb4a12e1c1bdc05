"""The faults a long run meets, on the smoke profile: Ctrl-C and SIGTERM stop a run with a checkpoint
and the command that resumes it; a full disk names the file and keeps the last checkpoint; one process
per run directory; damaged logs and caches are found, not trusted; bad paths end with one line and
write nothing."""

import errno
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure
from test_figures import SEEDS, decaying, write_run
from test_train import ROOT

from experiments import figures, sweep, train
from r3l_jax import checkpoint, run_log

FULL = os.strerror(errno.ENOSPC)
# Every run here: a cheap method to build (states observed) with a cached file of goal examples.
ARGS = ["--task", "valve", "--method", "sac_state_vice_reset_free", "--seeds", "1", "--profile", "smoke"]
ARGS += ["--no-progress", "--videos", "0"]
# The runs that take a signal: the cheapest to build, with no goal examples to make.
SIGNALLED_ARGS = [*ARGS[:3], "sac_state_true_reset_free", *ARGS[4:]]
CYCLE = 5  # env steps per cycle: the smoke profile's turn, of one policy
SWEEP_ARGS = ["--seeds", "1", "--tasks", "valve", "--methods", "sac_state_true_resets", "--profile", "smoke"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A finished 20-step run (4 cycles, a checkpoint after each, the last two kept), copied by each test."""
    out = tmp_path_factory.mktemp("trained") / "run"
    assert train.main([*ARGS, "--out", str(out), "--env-steps", "20"]) == 0
    return out


@pytest.fixture
def run(trained, tmp_path) -> Path:
    shutil.copytree(trained, tmp_path / "run")
    return tmp_path / "run"


def resume(run_dir: Path, env_steps: int = 20, args: list[str] = ARGS) -> int:
    return train.main([*args, "--out", str(run_dir), "--env-steps", str(env_steps), "--resume"])


def files(directory: Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


def logged_steps(run_dir: Path) -> list[int]:
    return [record["step"] for record in run_log.read_metrics(run_dir)]


def csv_steps(run_dir: Path) -> list[int]:
    return [int(line.split(",")[0]) for line in (run_dir / run_log.CSV).read_text().splitlines()[1:]]


def only_error(capsys) -> str:
    """The one error line a refused command ends with on stderr (after any info lines of the run)."""
    lines = capsys.readouterr().err.splitlines()
    errors = [line for line in lines if line.startswith("error: ")]
    assert errors == lines[-1:] and not any("Traceback" in line for line in lines), lines
    return errors[0]


def start_run(out: Path, stderr: Path) -> subprocess.Popen:
    """A 400-step run in a subprocess, returned once it has written its first checkpoint."""
    command = [sys.executable, "-m", "experiments.train", *SIGNALLED_ARGS, "--out", str(out), "--env-steps", "400"]
    with open(stderr, "w") as stderr_file:
        process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=stderr_file)
    wait_for_checkpoint(process, out, stderr)
    return process


def wait_for_checkpoint(process: subprocess.Popen, run_dir: Path, stderr: Path) -> None:
    deadline = time.time() + 600
    while checkpoint.latest_step(run_dir) is None and time.time() < deadline and process.poll() is None:
        time.sleep(0.1)
    assert process.poll() is None, stderr.read_text()


# ------------------------------------------------------------------------------------- signals


def test_ctrl_c_stops_after_the_cycle_in_flight_with_a_checkpoint_and_the_resume_command(tmp_path):
    out, stderr = tmp_path / "run", tmp_path / "stderr.txt"
    process = start_run(out, stderr)
    process.send_signal(signal.SIGINT)
    assert process.wait(timeout=120) == 128 + signal.SIGINT
    stopped = checkpoint.latest_step(out)
    command = f"python -m experiments.train --out {out} --resume"
    last_line = stderr.read_text().splitlines()[-1]
    assert last_line == f"SIGINT: {out} stopped at env step {stopped}, its checkpoint written; resume with: {command}"
    assert stopped < 400 and logged_steps(out) == list(range(0, stopped + 1, CYCLE))  # flushed, nothing after
    assert not (out / train.LOCK_FILE).exists()
    # The printed command goes on (here with a shorter schedule, to keep the test short).
    argv = shlex.split(command)[3:] + ["--env-steps", str(stopped + CYCLE), "--no-progress", "--videos", "0"]
    assert train.main(argv) == 0
    assert logged_steps(out) == csv_steps(out) == list(range(0, stopped + CYCLE + 1, CYCLE))


def test_a_second_signal_exits_at_once_and_the_last_checkpoint_stays_whole(tmp_path):
    out, stderr = tmp_path / "run", tmp_path / "stderr.txt"
    process = start_run(out, stderr)
    process.send_signal(signal.SIGTERM)
    process.send_signal(signal.SIGINT)  # both pending at once may come in either order
    assert process.wait(timeout=120) in (128 + signal.SIGINT, 128 + signal.SIGTERM)
    text = stderr.read_text()
    assert "stopping after the cycle in flight" in text and "again: exiting at once" in text, text
    assert "resume with" not in text
    stopped = checkpoint.latest_step(out)
    assert (out / train.LOCK_FILE).read_text().strip() == str(process.pid)  # left behind, holding nothing
    assert resume(out, env_steps=stopped + CYCLE, args=SIGNALLED_ARGS) == 0
    assert logged_steps(out) == csv_steps(out) == list(range(0, stopped + CYCLE + 1, CYCLE))


# ------------------------------------------------------------------------------------- a full disk


def full_disk_for(monkeypatch, module, name: str) -> None:
    """`module`'s writes to a file called `name` go to /dev/full, where each fails with ENOSPC as on a
    full disk."""

    def opening(path, mode="r", *args, **kwargs):
        failing = Path(path).name == name and any(m in mode for m in "wa")
        return open("/dev/full" if failing else path, mode, *args, **kwargs)

    monkeypatch.setattr(module, "open", opening, raising=False)


def failing_orbax_save(monkeypatch):
    async def save(*args, **kwargs):
        raise OSError(errno.ENOSPC, FULL)

    monkeypatch.setattr(checkpoint.ocp.StandardCheckpointHandler, "async_save", save)


@pytest.mark.parametrize(
    "fail, failing_file",
    [
        (lambda mp: full_disk_for(mp, checkpoint, checkpoint.MANIFEST_FILE), "checkpoints/25"),
        (failing_orbax_save, "checkpoints/25"),
        (lambda mp: full_disk_for(mp, run_log, run_log.JSONL), run_log.JSONL),
        (lambda mp: full_disk_for(mp, run_log, run_log.CSV), run_log.CSV),
    ],
    ids=["checkpoint manifest", "checkpoint state", "metrics.jsonl", "metrics.csv"],
)
def test_a_full_disk_names_the_file_and_keeps_the_last_checkpoint(run, fail, failing_file, monkeypatch, capsys):
    kept = files(run / "checkpoints" / "20")
    fail(monkeypatch)
    assert resume(run, env_steps=25) == 1
    message = f"error: {run / failing_file}: {FULL}; checkpoint 20 is whole, and --resume goes on once that is fixed"
    assert only_error(capsys) == message
    assert checkpoint.complete_steps(run) == [15, 20] and files(run / "checkpoints" / "20") == kept
    assert not list((run / "checkpoints").glob(".*")) and not (run / train.LOCK_FILE).exists()
    monkeypatch.undo()  # space is back
    assert resume(run, env_steps=25) == 0
    assert checkpoint.latest_step(run) == 25 and logged_steps(run) == csv_steps(run) == [0, 5, 10, 15, 20, 25]


def test_a_full_disk_while_drawing_a_sweeps_figures_names_them(tmp_path, monkeypatch, capsys):
    out = tmp_path / "sweep"
    write_run(out / "valve" / "r3l", decaying(2.0, 0.1), decaying(2.0, 0.2), 2000)  # finished: not trained again
    record = {"seeds": SEEDS, "profile": "smoke", "runs": [["valve", "r3l"]], "seed": 0}
    (out / sweep.SWEEP_FILE).write_text(json.dumps(record))
    argv = ["--seeds", str(SEEDS), "--tasks", "valve", "--methods", "r3l", "--profile", "smoke", "--out", str(out)]
    argv += ["--resume", "--no-progress"]

    savefig = Figure.savefig

    def savefig_on_a_full_disk(figure, path, **kwargs):
        with open("/dev/full", "wb") as full:
            savefig(figure, full, format="png", **kwargs)

    monkeypatch.setattr(Figure, "savefig", savefig_on_a_full_disk)
    assert sweep.main(argv) == 1
    assert only_error(capsys) == f"error: {out / figures.DEFAULT_OUT}: {FULL}"
    assert sorted(p.name for p in out.iterdir()) == [sweep.SWEEP_FILE, "valve"]
    monkeypatch.undo()
    assert sweep.main(argv) == 0 and (out / "summary.md").exists()


# ------------------------------------------------------------------------------------- one process per run


HOLD = """import fcntl, os, sys, time
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT)
fcntl.flock(fd, fcntl.LOCK_EX)
os.write(fd, str(os.getpid()).encode())
print("held", flush=True)
time.sleep(600)
"""


def test_a_run_directory_is_held_by_one_live_process_and_a_killed_ones_lock_holds_nothing(run, tmp_path, capsys):
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(run / train.LOCK_FILE)], stdout=subprocess.PIPE)
    try:
        assert holder.stdout.readline() == b"held\n"
        before = files(run)
        in_use = f"error: {run} is in use by process {holder.pid}: one process per run directory"
        assert resume(run) == 1 and only_error(capsys).startswith(in_use)
        assert train.main([*ARGS, "--out", str(run), "--env-steps", "20"]) == 1
        assert only_error(capsys).startswith(in_use)
        assert files(run) == before
    finally:
        holder.kill()
        holder.wait()
    assert resume(run) == 0  # resumed at its last step: evaluated again
    assert not (run / train.LOCK_FILE).exists()

    held_sweep = tmp_path / "sweep"
    with train.held(held_sweep):
        assert sweep.main([*SWEEP_ARGS, "--out", str(held_sweep)]) == 1
        assert only_error(capsys).startswith(f"error: {held_sweep} is in use by process {os.getpid()}")
    assert not held_sweep.exists() or not any(held_sweep.iterdir())


# ------------------------------------------------------------------------------------- damaged logs and caches


def cut_to_100_bytes(text: str) -> str:
    return text[:100]


def without_step_10(text: str) -> str:
    return "".join(line for line in text.splitlines(keepends=True) if not line.startswith('{"step": 10,'))


def second_line_cut(text: str) -> str:
    lines = text.splitlines(keepends=True)
    return lines[0] + lines[1][:40] + "\n" + "".join(lines[2:])


def second_line_twice(text: str) -> str:
    lines = text.splitlines(keepends=True)
    return "".join(lines[:2] + lines[1:])


@pytest.mark.parametrize(
    "damage, problem",
    [
        (cut_to_100_bytes, "no record of steps 0, 5, 10, 15, 20; line 1 is cut short"),
        (without_step_10, "no record of step 10"),
        (second_line_cut, "2: corrupt metrics record"),
        (second_line_twice, "more than one record of step 5"),
    ],
    ids=["cut to 100 bytes", "a gap", "a line cut in the middle", "a record twice"],
)
def test_a_damaged_log_is_refused_by_name_and_left_as_it_is(run, damage, problem, capsys):
    log = run / run_log.JSONL
    log.write_text(damage(log.read_text()))
    before = files(run)
    assert resume(run) == 1
    error = only_error(capsys)
    assert error.startswith(f"error: {log}") and problem in error and "checkpoint 20" in error, error
    assert files(run) == before


def test_a_damaged_goal_example_cache_a_checkpoint_learned_from_is_refused_untouched(run, capsys):
    cache = run / "goal_examples.npz"
    cache.write_bytes(cache.read_bytes()[:100])
    before = files(run)
    assert resume(run) == 1
    error = only_error(capsys)
    assert error.startswith(f"error: {cache}: not a readable .npz") and "the run's checkpoint learned from it" in error
    assert files(run) == before


def test_resumed_before_its_first_checkpoint_a_run_logs_again_from_step_0_and_remakes_a_damaged_cache(
    trained, run, capsys
):
    """As a run killed after its step-0 evaluation, before its first checkpoint, with its goal examples cut."""
    shutil.rmtree(run / "checkpoints")
    (run / run_log.JSONL).write_text((run / run_log.JSONL).read_text().splitlines(keepends=True)[0])
    examples = run / "goal_examples.npz"
    examples.write_bytes(examples.read_bytes()[:100])
    capsys.readouterr()
    assert resume(run) == 0
    assert f"{examples}: not a readable .npz of examples" in capsys.readouterr().err
    assert logged_steps(run) == csv_steps(run) == [0, 5, 10, 15, 20]
    assert_same_arrays(examples, trained / "goal_examples.npz")  # the config's seed makes them again
    for a, b in zip(run_log.read_metrics(run), run_log.read_metrics(trained), strict=True):
        assert {k: v for k, v in a.items() if not k.startswith("time/")} == {
            k: v for k, v in b.items() if not k.startswith("time/")
        }


def assert_same_arrays(path_a: Path, path_b: Path) -> None:
    with np.load(path_a) as a, np.load(path_b) as b:
        assert a.files == b.files
        for name in a.files:
            np.testing.assert_array_equal(a[name], b[name])


def test_a_damaged_cache_of_vae_images_is_made_again_from_the_seed(tmp_path, capsys):
    run_log.show_messages()  # as `main` does: onto this test's stderr
    config = train.config_from_args(train.parse_args([*ARGS, "--method", "vice_vae", "--out", str(tmp_path)]))
    train.random_state_images(tmp_path, config)
    images = tmp_path / "vae_images.npz"
    shutil.copy(images, tmp_path / "made.npz")
    images.write_bytes(images.read_bytes()[:-50])
    train.random_state_images(tmp_path, config)
    warning = capsys.readouterr().err.splitlines()[-1]
    assert warning.startswith(f"{images}: not a readable .npz of examples")
    assert warning.endswith("; made again from the config's seed")
    assert_same_arrays(images, tmp_path / "made.npz")


# ------------------------------------------------------------------------------------- paths


def refused_argv(tmp_path: Path, case: str) -> tuple[list[str], str]:
    """(argv, the error line) of a run or sweep refused for its --out or --goal-images."""
    a_file = tmp_path / "a_file"
    a_file.write_text("not a directory")
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    out = str(tmp_path / "run")
    return {
        "--out a file": ([*ARGS, "--out", str(a_file)], f"{a_file} is a file, not a directory"),
        "--out a file, resumed": (["--out", str(a_file), "--resume"], f"{a_file} is a file, not a directory"),
        "--out below a file": ([*ARGS, "--out", f"{a_file}/run"], f"cannot make {a_file}/run: {a_file} is a file"),
        "--out not writable": ([*ARGS, "--out", str(locked)], f"{locked} is not writable"),
        "--out below a folder not writable": (
            [*ARGS, "--out", f"{locked}/run"],
            f"cannot make {locked}/run: {locked} is not writable",
        ),
        "--goal-images a file": (
            [*ARGS, "--method", "sac_pixels_vice_reset_free", "--out", out, "--goal-images", str(a_file)],
            f"{a_file}: not a folder of goal images",
        ),
        "sweep --out a file": ([*SWEEP_ARGS, "--out", str(a_file)], f"{a_file} is a file, not a directory"),
    }[case]


@pytest.mark.parametrize(
    "case",
    [
        "--out a file",
        "--out a file, resumed",
        "--out below a file",
        "--out not writable",
        "--out below a folder not writable",
        "--goal-images a file",
        "sweep --out a file",
    ],
)
def test_an_unusable_path_ends_with_one_line_and_writes_nothing(case, tmp_path, monkeypatch, capsys):
    argv, message = refused_argv(tmp_path, case)
    if os.geteuid() == 0:  # root writes anywhere: deny what the mode bits deny, as for any other user
        real_access = os.access
        monkeypatch.setattr(os, "access", lambda p, mode: Path(p).name != "locked" and real_access(p, mode))
    before = files(tmp_path)
    main = sweep.main if case.startswith("sweep") else train.main
    assert main(argv) == 1
    assert only_error(capsys).startswith(f"error: {message}")
    assert files(tmp_path) == before and sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "locked"]
