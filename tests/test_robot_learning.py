"""The actor/learner split on the twin: the outbox and sequence rules, a learner killed and
restarted under a running actor (which records its control period) and then that actor replaced,
and the CLI's refusals of bad input."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from envs import goals as goal_data
from envs.robot import SafeRobot, joint_limits, make_twin
from experiments import robot
from experiments.robot_actor import Actor, ActorSettings
from experiments.robot_learner import accept, initial_state, make_parts
from r3l_jax import counters, transport

REPO = Path(__file__).resolve().parents[1]


def test_outbox_resends_from_a_rewind_and_forgets_what_is_saved():
    outbox, sent = transport.Outbox(size=4), []
    for seq in range(3):
        outbox.add(seq, bytes([seq]))
    assert outbox.flush(lambda m: sent.append(m[0]) or True) == 3
    outbox.rewind(1)
    outbox.flush(lambda m: sent.append(m[0]) or True)
    assert sent == [0, 1, 2, 1, 2]
    outbox.forget_through(1)
    assert [seq for seq, _ in outbox.messages] == [2]
    refused = outbox.flush(lambda m: False)
    assert refused == 0
    for seq in range(3, 8):
        outbox.add(seq, bytes([seq]))
    assert outbox.dropped == 2 and [seq for seq, _ in outbox.messages] == [4, 5, 6, 7]
    with pytest.raises(ValueError, match="does not follow"):
        outbox.add(9, b"")


def test_transitions_arrive_in_order_and_the_newest_parameters_come_back(tmp_path):
    ends = (f"ipc://{tmp_path}/transitions", f"ipc://{tmp_path}/params")
    learner, actor = transport.LearnerLink(*ends), transport.ActorLink(*ends)
    try:
        outbox, obs = transport.Outbox(size=500), {"pixels": np.zeros((4, 4, 3), np.uint8)}
        for seq in range(300):
            outbox.add(seq, transport.transition_message(seq, obs, np.full(9, seq, np.float32), obs))
        deadline, received = time.monotonic() + 30, []
        while len(received) < 300 and time.monotonic() < deadline:
            outbox.flush(actor.send)
            received += learner.receive(timeout_ms=50, limit=100)
        assert [int(m["seq"]) for m in received] == list(range(300))
        assert all(np.all(m["action"] == m["seq"]) for m in received)
        message, version = None, 0
        while message is None and version < 100:  # a subscriber sees what is published once it has joined
            learner.publish(transport.LearnerStatus(299, 99, "a", version), {"w": np.float32(version)})
            time.sleep(0.05)
            message, version = actor.latest(), version + 1
        status, parameters = message
        assert status.held == 299 and float(parameters["w"]) == status.resends
    finally:
        actor.close()
        learner.close()


def test_the_learner_takes_only_the_next_sequence_number():
    assert [accept(4, seq) for seq in (5, 4, 0, 6)] == ["take", "duplicate", "duplicate", "gap"]


def _goal_folder(path: Path) -> Path:
    path.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        Image.fromarray(rng.integers(0, 255, (24, 24, 3), np.uint8)).save(path / f"goal_{i}.png")
    return path


def _learner(argv: list[str]) -> subprocess.Popen:
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    return subprocess.Popen([sys.executable, "-m", "experiments.robot", *argv, "--role", "learner"], cwd=REPO, env=env)


def _step_until(actor: Actor, done, seconds: float, step: bool = True) -> None:
    deadline = time.monotonic() + seconds
    while not done():
        assert time.monotonic() < deadline, "timed out"
        if not (step and actor.step()):
            time.sleep(0.05)
        time.sleep(0.005)  # an unpaced twin would otherwise take a core from the learner


def test_a_learner_or_an_actor_killed_and_restarted_leaves_every_transition_once(tmp_path):
    """Transitions 0..59 of the twin reach the learner's replay in order, each once, although
    the learner is SIGKILLed mid-run (the actor acting on meanwhile) and started again, and then the
    actor dies (its link gone with whatever it had not sent) and a new one takes over the hand; the
    first actor writes its control period's record as it goes."""
    run, goals = tmp_path / "run", _goal_folder(tmp_path / "goals")
    argv = ["--twin", "valve", "--profile", "smoke", "--out", str(run), "--goal-images", str(goals)]
    argv += ["--env-steps", "60", "--checkpoint-every", "10"]
    args = robot.parse_args(argv)
    parts = make_parts(robot.run_config(args))
    size = parts.config.iteration.image_size
    twin = make_twin("valve", speed=None, image_size=size)
    # The VAE's images, as noise: what is tested is the transport, and making real ones takes a minute.
    run.mkdir()
    count, rng = parts.config.vae_images, np.random.default_rng(0)
    goal_data.save_examples(
        run / "vae_images.npz",
        {
            "pixels": rng.integers(0, 255, (count, size, size, 3), np.uint8),
            "claw_qpos": np.zeros((count, 9), np.float32),
            "last_action": np.zeros((count, 9), np.float32),
            "state_obs": np.zeros((count, twin.env.state_obs_size), np.float32),
        },
    )
    link = transport.ActorLink(*robot.endpoints(args))
    period_file = run / robot.PERIOD_FILE
    settings = ActorSettings(period_file=period_file, report_every=10)
    actor = Actor(parts, SafeRobot(twin, joint_limits(twin.env.mj_model)), link, settings)
    learner = _learner(argv)
    try:
        _step_until(actor, lambda: actor.seq == 35, 300)
        _step_until(actor, lambda: actor.receive() or actor.status.held == 34, 300, step=False)
        # Killed holding 0..34, its checkpoint at 30: 30..34 must come again from the actor.
        learner.send_signal(signal.SIGKILL)
        learner.wait()
        before = actor.steps
        for _ in range(20):
            assert actor.step()  # no learner: the actor acts on its last policy
        assert actor.steps == before + 20
        learner = _learner(argv)
        _step_until(actor, lambda: actor.receive() or actor.status.held >= 44, 300)
        # The actor dies as a killed process does: its socket closes, unsent transitions and its
        # outbox are lost. A new actor numbers on from what the learner holds.
        first_actor_steps = actor.steps
        link.close()
        link = transport.ActorLink(*robot.endpoints(args))
        twin = make_twin("valve", speed=None, image_size=size)
        actor = Actor(parts, SafeRobot(twin, joint_limits(twin.env.mj_model)), link)
        _step_until(actor, lambda: learner.poll() is not None, 300)
        assert learner.returncode == 0
    finally:
        if learner.poll() is None:
            learner.kill()
        link.close()
    state = initial_state(parts, run)
    assert int(state.held) == 59
    assert counters.to_int(state.train.env_steps) == 60
    replay = state.train.forward.replay
    seqs = np.asarray(replay.transitions["seq"][: int(replay.num_segments)]).ravel()
    assert seqs.tolist() == list(range(60))
    written = json.loads(period_file.read_text())  # the first actor's last write of every 10 steps
    assert written["steps"] % 10 == 9 and written["steps"] <= first_actor_steps
    assert written["target_period_ms"] is None  # an unpaced twin: periods, but no deviation from one
    assert written["period_ms"]["median"] > 0 and 0 < written["step_work_ms"]["median"] <= written["period_ms"]["max"]
    assert written["safety_events"] == sum(written["safety_events_by_kind"].values())
    assert actor.period_report()["steps"] == actor.steps


def _video(path: Path) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (32, 24))
    for _ in range(3):
        writer.write(np.zeros((24, 32, 3), np.uint8))
    writer.release()
    return path


@pytest.mark.parametrize(
    "case, named",
    [
        ("latency", "action_latency=35 ms"),
        ("speed", "twin speed 10000"),
        ("empty_goals", "no goal images"),
        ("camera", "cannot be opened"),
        ("port", "/dev/no-such-port"),
    ],
)
def test_bad_input_ends_in_one_line_before_the_robot_moves(tmp_path, capsys, case, named):
    (tmp_path / "empty").mkdir()
    out = ["--out", str(tmp_path / "run"), "--profile", "smoke"]
    argv = {
        "latency": ["--twin", "valve", "--latency-ms", "35"],
        "speed": ["--twin", "valve", "--speed", "10000"],
        "empty_goals": ["--twin", "valve", "--goal-images", str(tmp_path / "empty")],
        "camera": ["--dclaw", "/dev/ttyUSB0", "--camera", str(tmp_path / "none.avi"), "--goal-images", "x"],
        "port": ["--dclaw", "/dev/no-such-port", "--camera", str(_video(tmp_path / "v.avi"))],
    }[case]
    if case in ("camera", "port"):
        argv = [a if a != "x" else str(_goal_folder(tmp_path / "goals")) for a in argv]
        argv += [] if "--goal-images" in argv else ["--goal-images", str(_goal_folder(tmp_path / "goals"))]
    assert robot.main(argv + out) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and named in err[0], err
    assert not (tmp_path / "run").exists()


def test_captured_goal_photos_load_as_goal_images(tmp_path):
    folder = tmp_path / "goals"
    argv = ["--twin", "valve", "--capture-goals", "2", "--capture-every", "0", "--goal-images", str(folder)]
    assert robot.main(argv) == 0
    assert goal_data.load_goal_images(folder, 16).shape == (2, 16, 16, 3)
