"""The actor/learner split on the twin: the outbox and sequence rules, transitions lost for good
(after an actor and then the learner died, or an outbox overflowed) ending the learner with an error
that names them, an actor process killed and replaced under a running learner and then the learner
process killed and restarted under the new actor (each actor recording its control period), the
learner's evaluation in the simulator beside a simulated run's, and the CLI's refusals of bad
input."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import jax
import numpy as np
import pytest
from PIL import Image

import envs
from envs import dclaw
from envs import goals as goal_data
from experiments import compare_runs, robot
from experiments import train as sim_train
from experiments.profiles import make_run_config
from experiments.robot_actor import asks_resend
from experiments.robot_learner import (
    Intake,
    Learner,
    LearnerError,
    LearnerSettings,
    accept,
    check_method,
    init_state,
    initial_state,
    make_parts,
    one_seed_run,
)
from r3l_jax import counters, methods, transport, vae
from r3l_jax import iteration as it
from r3l_jax.run_log import MetricsWriter, read_metrics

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


def _sent(outbox: transport.Outbox, send=lambda message: True) -> list:
    """What a flush sends, decoded: a transition as its number, a `Lost` as itself."""
    sent = []

    def record(message: bytes) -> bool:
        if not send(message):
            return False
        decoded = transport.decode(message)
        sent.append(transport.Lost(**decoded["lost"]) if "lost" in decoded else decoded["seq"])
        return True

    outbox.flush(record)
    return sent


def _tiny(seq: int) -> bytes:
    obs = {"x": np.zeros(1, np.float32)}
    return transport.transition_message(seq, obs, np.zeros(9, np.float32), obs)


def test_an_outbox_asked_for_what_it_no_longer_holds_says_which_are_lost():
    # A new actor, numbered on from 30, asked for 25 by a learner restarted from its checkpoint.
    outbox = transport.Outbox(size=100)
    assert outbox.rewind(30) is None  # where it starts numbering: it has lost nothing
    for seq in range(30, 33):
        outbox.add(seq, _tiny(seq))
    assert _sent(outbox) == [30, 31, 32]
    assert outbox.rewind(25) == transport.Lost(25, 29) and outbox.rewind(25).count == 5
    assert _sent(outbox, send=lambda message: False) == []  # refused: it is said at the next flush
    assert _sent(outbox) == [transport.Lost(25, 29), 30, 31, 32]
    assert _sent(outbox) == []  # said once
    assert outbox.rewind(31) is None and _sent(outbox) == [31, 32]
    # An outbox of 4 that overflowed, and one emptied by the learner's checkpoints.
    outbox = transport.Outbox(size=4)
    for seq in range(8):
        outbox.add(seq, _tiny(seq))
    assert outbox.dropped == 4 and outbox.rewind(2) == transport.Lost(2, 3)
    assert outbox.rewind(4) is None and _sent(outbox) == [4, 5, 6, 7]  # a newer request replaces it
    outbox.forget_through(7)
    assert outbox.rewind(6) == transport.Lost(6, 7) and outbox.rewind(8) is None


def test_the_learner_sorts_transitions_and_stops_on_the_next_one_lost():
    intake = Intake(held=24, saved=24)
    verdicts = [intake.sort({"seq": seq}) for seq in (24, 27, 28)]
    assert verdicts == ["drop", "ask", "drop"] and (intake.duplicates, intake.gaps, intake.resends) == (1, 2, 1)
    assert intake.sort({"seq": 25}) == "take" and not intake.waiting
    intake.held = 25  # as its taker sets it
    # Said to other learners: one that held 30 (this one, further back, hears of its own), one that held 11.
    for said in (transport.Lost(31, 40), transport.Lost(12, 20)):
        assert intake.sort(transport.decode(transport.lost_message(said))) == "drop"
    with pytest.raises(LearnerError, match=r"transitions 26\.\.29 \(4\) are lost.*0\.\.25 checkpointed"):
        intake.sort(transport.decode(transport.lost_message(transport.Lost(26, 29))))


def _exchange(
    intake: Intake,
    taken: list[int],
    links: tuple[transport.LearnerLink, transport.ActorLink],
    outbox: transport.Outbox,
    heard: transport.LearnerStatus | None,
    until,
    seconds: float = 20,
) -> transport.LearnerStatus | None:
    """The protocol of `Learner.step` and `Actor.receive`/`step`, without the learning or the acting,
    over real links in this one process, until `until(heard)`: the learner publishes its status and
    sorts what arrives (a transition taken is appended to `taken`); the actor re-sends when asked,
    forgets what is saved and flushes its outbox. Fails after `seconds` (a stall); returns the last
    status the actor heard."""
    learner_link, actor_link = links
    deadline = time.monotonic() + seconds
    while not until(heard):
        assert time.monotonic() < deadline, f"stalled: held {intake.held}, {intake.gaps} gaps"
        learner_link.publish(intake.status, {})
        message = actor_link.latest()
        if message is not None:
            previous, heard = heard, message[0]
            if asks_resend(previous, heard):
                outbox.rewind(heard.held + 1)
            outbox.forget_through(heard.saved)
        outbox.flush(actor_link.send)
        for arrived in learner_link.receive(timeout_ms=20, limit=64):
            verdict = intake.sort(arrived)
            if verdict == "take":
                taken.append(int(arrived["seq"]))
                intake.held = taken[-1]
            elif verdict == "ask":
                learner_link.publish(intake.status, {})
    return heard


def _links(path: Path, name: str) -> tuple[transport.LearnerLink, transport.ActorLink]:
    ends = (f"ipc://{path}/{name}_transitions", f"ipc://{path}/{name}_params")
    return transport.LearnerLink(*ends), transport.ActorLink(*ends)


def _close(links: tuple) -> None:
    for link in reversed(links):
        link.close()


def test_after_an_actor_and_then_the_learner_died_the_lost_transitions_stop_the_learner(tmp_path):
    """The learner checkpointed at 25 and took 25..29 from an actor that then died; the new actor
    numbered on from 30, and the learner died before its next checkpoint. Started again from its
    checkpoint, it asks for 25, hears that 25..29 are lost and stops, holding 0..24 as it did; started
    again beside a new actor it goes on from 25, taking each transition once."""
    outbox = transport.Outbox(size=100)
    for seq in range(30, 40):
        outbox.add(seq, _tiny(seq))
    # What the new actor heard from the learner that died.
    heard = transport.LearnerStatus(held=29, saved=24, incarnation="dead", resends=0)
    intake, taken = Intake(held=24, saved=24), list(range(25))  # the restarted learner, as checkpointed
    links = _links(tmp_path, "restarted")
    try:
        with pytest.raises(LearnerError, match=r"transitions 25\.\.29 \(5\) are lost") as stopped:
            _exchange(intake, taken, links, outbox, heard, until=lambda heard: False)
    finally:
        _close(links)
    assert "0..24 checkpointed" in str(stopped.value)
    assert taken == list(range(25)) and intake.held == 24 and intake.duplicates == 0

    # The learner again, beside a new actor: it numbers on from what the learner holds.
    intake, outbox, links = Intake(held=24, saved=24), transport.Outbox(size=100), _links(tmp_path, "again")
    try:
        heard = _exchange(intake, taken, links, outbox, None, until=lambda heard: heard is not None)
        assert heard.held == 24
        for seq in range(heard.held + 1, 35):
            outbox.add(seq, _tiny(seq))
        _exchange(intake, taken, links, outbox, heard, until=lambda heard: intake.held == 34)
    finally:
        _close(links)
    assert taken == list(range(35)) and intake.duplicates == 0


def test_an_outbox_overflowed_past_what_the_learner_lacks_stops_the_learner(tmp_path):
    """The learner took 0..9 and was then out of reach while the actor made 10..29 into an outbox of
    10: back, it finds a gap, asks for 10 and hears that 10..19 are lost; it stops holding 0..9."""
    outbox, intake, taken = transport.Outbox(size=10), Intake(held=-1, saved=-1), []
    links = _links(tmp_path, "link")
    try:
        for seq in range(10):
            outbox.add(seq, _tiny(seq))
        # Until the actor has heard that 0..9 are held, as an actor has heard a learner before it acts.
        heard = _exchange(intake, taken, links, outbox, None, until=lambda heard: heard is not None and heard.held == 9)
        for seq in range(10, 30):  # nothing sent: no learner in reach
            outbox.add(seq, _tiny(seq))
        assert outbox.dropped == 20 and outbox.next_to_send == 10
        with pytest.raises(LearnerError, match=r"transitions 10\.\.19 \(10\) are lost.*0\.\.9 checkpointed"):
            _exchange(intake, taken, links, outbox, heard, until=lambda heard: False)
    finally:
        _close(links)
    assert taken == list(range(10)) and intake.resends == 1 and intake.gaps >= 1


def _goal_folder(path: Path) -> Path:
    path.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        Image.fromarray(rng.integers(0, 255, (24, 24, 3), np.uint8)).save(path / f"goal_{i}.png")
    return path


def _noise_vae_images(run: Path, parts) -> None:
    """The VAE's images in `run`, as noise: what is tested is the learner around the VAE, and making
    real ones takes a minute."""
    run.mkdir()
    count, size, rng = parts.config.vae_images, parts.config.iteration.image_size, np.random.default_rng(0)
    goal_data.save_examples(
        run / "vae_images.npz",
        {
            "pixels": rng.integers(0, 255, (count, size, size, 3), np.uint8),
            "claw_qpos": np.zeros((count, 9), np.float32),
            "last_action": np.zeros((count, 9), np.float32),
            "state_obs": np.zeros(
                (count, envs.load(parts.config.iteration.task, image_size=None).state_obs_size), np.float32
            ),
        },
    )


def _process(argv: list[str], role: str) -> subprocess.Popen:
    """`experiments.robot` as the `role` given (learner or actor), on the CPU."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    return subprocess.Popen([sys.executable, "-m", "experiments.robot", *argv, "--role", role], cwd=REPO, env=env)


def _wait_for(done, running: tuple[subprocess.Popen, ...], seconds: float = 600) -> None:
    """Poll until `done()`, failing at once if a process of `running` exits first (`done` needs it).
    The default allows for a learner and an actor starting side by side on a loaded 2-core machine."""
    deadline = time.monotonic() + seconds
    while not done():
        assert all(process.poll() is None for process in running), "a process the wait needs has exited"
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def _recorded_steps(period_file: Path) -> int:
    """The control steps an actor's last record of its period counts; -1 before it writes one."""
    return json.loads(period_file.read_text())["steps"] if period_file.exists() else -1


def _evaluated_at(run: Path) -> list[int]:
    return [record["step"] for record in read_metrics(run)]


def test_a_learner_or_an_actor_killed_and_restarted_leaves_every_transition_once(tmp_path):
    """Transitions 0..59 of the twin reach the learner's replay in order, each once, its checkpoint
    and evaluation log intact, although, learner and actor each a process of their own, the actor is
    SIGKILLed while the learner receives and a new one takes over the hand (numbering on from what
    the learner holds), and then the learner is SIGKILLed past its checkpoint at 25 (the new actor
    acting on meanwhile) and started again; the killed actor left its control period's record."""
    run, goals = tmp_path / "run", _goal_folder(tmp_path / "goals")
    argv = ["--twin", "valve", "--profile", "smoke", "--out", str(run), "--goal-images", str(goals)]
    argv += ["--env-steps", "60", "--checkpoint-every", "25"]
    parts = make_parts(robot.run_config(robot.parse_args(argv)))
    _noise_vae_images(run, parts)
    # The twin at real time, at ordinary priority on a shared machine; its record of the period every
    # 5 steps is where the test reads how far an actor has got.
    report_every, period_file = 5, run / robot.PERIOD_FILE
    actor_argv = [*argv, "--realtime-priority", "0", "--period-report-every", str(report_every)]
    # At most 50 steps: the new actor must make at least 50..59.
    learner, actor = _process(argv, "learner"), _process([*actor_argv, "--actor-steps", "50"], "actor")
    processes = [learner, actor]
    try:
        # Killed 20 steps in, ahead of the learner, which works through what it sent while the new
        # actor starts; what it had not sent is lost with it.
        _wait_for(lambda: _recorded_steps(period_file) >= 4 * report_every - 1, (learner, actor))
        actor.send_signal(signal.SIGKILL)
        assert actor.wait() == -signal.SIGKILL
        killed = json.loads(period_file.read_text())
        period_file.unlink()
        actor = _process(actor_argv, "actor")
        processes.append(actor)
        # Killed past its checkpoint at 25 and its evaluation at 30: the transitions after 24 must
        # come again from the actor, and the evaluation at 30 is cut from the log and made again.
        _wait_for(lambda: 30 in _evaluated_at(run) and _recorded_steps(period_file) >= 0, (learner, actor))
        learner.send_signal(signal.SIGKILL)
        learner.wait()
        acted = _recorded_steps(period_file)
        # No learner: the actor acts on its last policy.
        _wait_for(lambda: _recorded_steps(period_file) >= acted + 2 * report_every, (actor,))
        learner = _process(argv, "learner")
        processes.append(learner)
        _wait_for(lambda: learner.poll() is not None, (actor,))
        assert learner.returncode == 0
        actor.send_signal(signal.SIGTERM)  # it parks the hand and writes its record as the checkpoint is read
        state = initial_state(parts, run)
        assert actor.wait(timeout=60) == 0
    finally:
        for process in processes:
            if process.poll() is None:
                process.kill()
                process.wait()
    assert int(state.held) == 59
    assert counters.to_int(state.train.env_steps) == 60
    replay = state.train.forward.replay
    seqs = np.asarray(replay.transitions["seq"][: int(replay.num_segments)]).ravel()
    assert seqs.tolist() == list(range(60))
    # The killed actor's last write of every 5 steps.
    assert killed["steps"] % report_every == report_every - 1 and killed["control_thread"] == "ordinary"
    assert killed["target_period_ms"] == 100 and killed["period_ms"]["median"] > 0
    assert 0 < killed["step_work_ms"]["median"] <= killed["period_ms"]["max"]
    stopped = json.loads(period_file.read_text())  # the new actor's, written as it stopped
    assert stopped["steps"] >= acted + 2 * report_every
    for record in (killed, stopped):
        assert record["safety_events"] == sum(record["safety_events_by_kind"].values())
    # Evaluated every cycle of 10 transitions by default (the smoke profile's interval, as a simulated
    # run rounds it), each once: the one at 30, after checkpoint 25, was written again after the kill.
    evaluations = read_metrics(run)
    assert [record["step"] for record in evaluations] == list(range(0, 61, 10))
    assert all(0 <= record["eval/success/seed_0"] <= 1 and record["eval/measure"] is not None for record in evaluations)


def test_an_actor_waiting_for_its_first_policy_parks_and_ends_on_a_stop(tmp_path):
    """No learner has sent a policy: the watchdog holds the hand, and a stop file parks it and ends
    the actor's run then, not only once a policy arrives."""
    run = tmp_path / "run"
    args = robot.parse_args(["--twin", "valve", "--profile", "smoke", "--out", str(run), "--realtime-priority", "0"])
    config = robot.run_config(args)
    twin = robot.open_robot(args, config.iteration.image_size)
    run.mkdir()
    (run / robot.STOP_FILE).touch()
    polls = []

    def waited_too_long() -> bool:  # bounds the wait, so that an actor that would wait on fails instead
        polls.append(None)
        return len(polls) > 2000  # 100 s of polls every half period

    robot.actor_main(args, make_parts(config), twin, done=waited_too_long)
    assert len(polls) <= 2000
    report = json.loads((run / robot.PERIOD_FILE).read_text())
    assert report["steps"] == 0 and report["safety_events_by_kind"]["parked"] == 1


def _received(count: int, size: int) -> list[dict]:
    """`count` transitions of random observations and actions, as the learner receives them."""
    rng = np.random.default_rng(0)
    observations = [
        {
            "pixels": rng.integers(0, 255, (size, size, 3), np.uint8),
            "claw_qpos": rng.uniform(-1, 1, dclaw.NUM_JOINTS).astype(np.float32),
            "last_action": rng.uniform(-1, 1, dclaw.NUM_JOINTS).astype(np.float32),
        }
        for _ in range(count + 1)
    ]
    actions = rng.uniform(-1, 1, (count, dclaw.NUM_JOINTS)).astype(np.float32)
    return [
        transport.decode(transport.transition_message(seq, observations[seq], actions[seq], observations[seq + 1]))
        for seq in range(count)
    ]


def _bits(x) -> tuple:
    x = jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x
    x = np.asarray(x)
    return x.dtype, x.shape, x.tobytes()


def test_the_learners_evaluation_is_the_simulated_runs_and_changes_no_training_number(tmp_path):
    """Two learners take the same 20 transitions, one evaluating in the simulator every cycle of 10:
    their states end bitwise equal; the one evaluating logged a simulated run's metrics at 0, 10 and
    20, and its evaluation at a count gives the logged numbers again."""
    parts = make_parts(robot.run_config(robot.parse_args(["--twin", "valve", "--profile", "smoke", "--out", "x"])))
    config = parts.config
    size = config.iteration.image_size
    photos = np.random.default_rng(1).integers(0, 255, (4, size, size, 3), np.uint8)
    received = _received(config.env_steps, size)
    learners = {}
    for name, eval_every in (("evaluated", 10), ("not_evaluated", None)):
        run = tmp_path / name
        _noise_vae_images(run, parts)
        goals = sim_train.goal_examples(run, config, photos, resumed=False, progress=False)
        learner = Learner(parts, run, goals, link=None, settings=LearnerSettings(eval_every=eval_every))
        for message in received:
            learner.take(message)
        learner.close()
        learners[name] = learner
    evaluated, plain = learners["evaluated"].state, learners["not_evaluated"].state
    assert int(evaluated.held) == 19 and counters.to_int(evaluated.train.grad_steps) > 0
    assert jax.tree.structure(evaluated) == jax.tree.structure(plain)
    assert [_bits(x) for x in jax.tree.leaves(evaluated)] == [_bits(x) for x in jax.tree.leaves(plain)]

    records = read_metrics(tmp_path / "evaluated")
    assert not (tmp_path / "not_evaluated" / "metrics.jsonl").exists()
    assert [record["step"] for record in records] == [0, 10, 20]
    names = {"eval/measure", "eval/success", "eval/measure/seed_0", "eval/success/seed_0"}
    assert all(set(record) == {"step"} | names for record in records)
    again = learners["evaluated"].evaluation(evaluated.train, 20)
    starts = len(it.make_iteration(config.iteration, 1).env.eval_starts)
    assert again["eval/measure"].shape == again["eval/success"].shape == (1, starts)
    assert {"step": 20} | sim_train.seed_means(again) == records[-1]


def _shape(x) -> tuple:
    return x.shape, x.dtype


def _beside_a_simulated_run(config) -> tuple:
    """The learner's train state and a one-seed simulated run's, as abstract arrays, and the
    simulated run's evaluation of the learner's, as abstract measures, with its count of starts."""
    parts, iteration = make_parts(config), it.make_iteration(config.iteration, 1)
    uses_vae = config.iteration.method_spec.encoder == "vae"

    def frozen_vae(key):
        return vae.init(parts.networks.vae, key) if uses_vae else None

    key = jax.random.key(0)
    learner = jax.eval_shape(lambda k: init_state(parts, k, frozen_vae(k)).train, key)
    simulated = jax.eval_shape(lambda k: it.init_run(iteration.parts, k, frozen_vae(k)).train, key)
    evaluate = it.make_evaluate(iteration, 1)
    measures = jax.eval_shape(lambda train, k: evaluate(one_seed_run(train), k), learner, key)
    return learner, simulated, measures, len(iteration.env.eval_starts)


def test_the_simulated_evaluation_reads_the_learners_train_state_for_every_method_a_robot_runs():
    """For each method the learner runs, its task policy and VAE have the shapes of a simulated run's,
    and the simulated run's evaluation takes the learner's train state."""
    runnable = []
    for method in methods.METHODS:
        config = make_run_config("smoke", "valve", method)
        try:
            check_method(config.iteration)
        except LearnerError:
            continue
        runnable.append(method)
        learner, simulated, measures, starts = _beside_a_simulated_run(config)
        assert jax.tree.map(_shape, learner.forward.sac) == jax.tree.map(_shape, simulated.forward.sac), method
        assert jax.tree.map(_shape, learner.vae) == jax.tree.map(_shape, simulated.vae), method
        assert measures["eval/measure"].shape == measures["eval/success"].shape == (1, starts), method
    assert "r3l" in runnable and len(runnable) > 1


def test_a_twins_run_config_is_the_simulated_runs_at_the_same_budget_and_seed(tmp_path):
    out = ["--out", str(tmp_path)]
    for budget, eval_every in (
        (["--env-steps", "20000"], 1000),
        (["--env-steps", "20000", "--eval-every", "250"], 200),
    ):
        budget += ["--seed", "3", "--profile", "cpu"]
        twin = robot.run_config(robot.parse_args(["--twin", "valve", *out, *budget]))
        simulated = sim_train.config_from_args(
            sim_train.parse_args(["--task", "valve", "--method", "r3l", "--seeds", "1", *out, *budget])
        )
        assert twin == simulated
        assert robot.twin_eval_every(robot.parse_args(["--twin", "valve", *out, *budget]), twin) == eval_every
    dclaw_args = robot.parse_args(["--dclaw", "/dev/ttyUSB0", "--goal-images", "x", *out, "--profile", "cpu"])
    assert robot.twin_eval_every(dclaw_args, robot.run_config(dclaw_args)) is None


def test_compare_runs_puts_the_evaluations_of_two_runs_side_by_side(tmp_path, capsys):
    logged = {
        "twin": [(0, {"eval/measure": 0.5, "eval/success": 0.0}), (10, {"eval/measure": 0.25, "eval/success": 0.5})],
        "sim": [
            (0, {"eval/measure": 0.5, "eval/success": 0.0, "loss": 1.0}),
            (5, {"loss": 2.0}),  # a training record, with no evaluation
            (10, {"eval/measure": float("nan"), "eval/success": 1.0, "loss": 3.0}),
            (20, {"eval/measure": 0.125, "eval/success": 1.0, "loss": 4.0}),
        ],
    }
    for name, records in logged.items():
        with MetricsWriter(tmp_path / name, tensorboard=False) as writer:
            for step, record in records:
                writer.write(step, record)
    assert compare_runs.main([str(tmp_path / "twin"), str(tmp_path / "sim"), "--out", str(tmp_path / "c.csv")]) == 0
    assert (tmp_path / "c.csv").read_text().splitlines() == [
        "step,twin/eval/measure,twin/eval/success,sim/eval/measure,sim/eval/success",
        "0,0.5,0.0,0.5,0.0",
        "10,0.25,0.5,,1.0",
        "20,,,0.125,1.0",
    ]
    (tmp_path / "none").mkdir()
    assert compare_runs.main([str(tmp_path / "twin"), str(tmp_path / "none")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: no evaluation logged in") and "none" in err[0]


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
        ("eval_on_dclaw", "--eval-every evaluates in the task's simulator"),
        ("eval_zero", "--eval-every must be >= 1"),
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
        "eval_on_dclaw": ["--dclaw", "/dev/ttyUSB0", "--camera", "0", "--eval-every", "100"],
        "eval_zero": ["--twin", "valve", "--eval-every", "0"],
    }[case]
    if case in ("camera", "port", "eval_on_dclaw"):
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
