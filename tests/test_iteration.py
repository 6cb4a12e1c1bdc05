"""The compiled R3L cycle: every method runs with finite metrics, each program compiles once, both
program cuts agree, evaluation leaves training alone, and episodic resets happen at turn starts."""

import dataclasses
import functools
import logging
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import dclaw
from envs import goals as goal_data
from r3l_jax import counters, methods, vae
from r3l_jax import iteration as it
from r3l_jax.config import tiny

SEEDS, H = 2, 3


def small_config(method: str, **overrides) -> it.IterationConfig:
    return it.IterationConfig(
        task="valve",
        method=method,
        learner=tiny(it.default_learner("valve")),
        turn_length=H,
        image_size=16,
        replay_capacity=4 * H,
        vice_steps=1,
        physics="c",
        **overrides,
    )


@pytest.fixture(scope="module")
def examples():
    return goal_data.make_goal_examples("valve", jax.random.key(0), n=4, image_size=16)


def start(config: it.IterationConfig, examples):
    iteration = it.make_iteration(config, SEEDS)
    method = config.method_spec
    vae_state = None
    if method.encoder == "vae":
        one = vae.init(iteration.networks.vae, jax.random.key(1))
        vae_state = jax.tree.map(lambda x: jnp.stack([x] * SEEDS), one)
    vice_examples = it.goal_observations(method, examples)
    goals = it.GoalExamples(vice_examples, vice_examples if method.second and method.second.goal == "reset" else None)
    state = iteration.init(jax.random.split(jax.random.key(0), SEEDS), vae_state)
    return iteration, state, iteration.classifier_goals(goals, None if vae_state is None else one)


def copy(tree):
    return jax.tree.map(jnp.copy, tree)


def _fields(method: methods.Method) -> tuple:
    return (method.forward, method.second, method.observation, method.encoder, method.resets)


# A method whose fields equal an earlier one's builds the same program (the Fig. 4 cells
# sac_pixels_vice_reset_free and sac_pixels_true_reset_free are `vice` and `sac_true`); r3l_no_vae
# runs in the program-cut test below.
DISTINCT = [
    m.name
    for i, m in enumerate(methods.METHODS.values())
    if m.name != "r3l_no_vae" and _fields(m) not in [_fields(n) for n in list(methods.METHODS.values())[:i]]
]
# The other Fig. 4 cells are observation x reward x resets; the cells run here hold every pair of
# those choices, and each of these two only combines paths that run in them (pixels with resets in
# sac_pixels_true_resets, the classifier with resets in sac_state_vice_resets).
PAIRS_ELSEWHERE = {"sac_pixels_vice_resets", "sac_state_true_resets"}
RUN = [name for name in DISTINCT if name not in PAIRS_ELSEWHERE]


def test_only_exact_duplicates_are_skipped():
    skipped = set(methods.METHODS) - set(DISTINCT) - {"r3l_no_vae"}
    assert skipped == {"sac_pixels_vice_reset_free", "sac_pixels_true_reset_free"}


def fig4_choices(names) -> set[tuple]:
    """(observation, reward, resets) of the single-policy methods without a VAE: the Fig. 4 cells."""
    cells = [methods.get(name) for name in names]
    return {(m.observation, m.forward.extrinsic, m.resets) for m in cells if m.second is None and m.encoder == "conv"}


def test_the_cells_run_hold_every_pair_of_choices():
    run, every = fig4_choices(RUN), fig4_choices(methods.METHODS)
    assert len(every) == 8
    for i, j in ((0, 1), (0, 2), (1, 2)):
        assert {(c[i], c[j]) for c in run} == {(c[i], c[j]) for c in every}


@pytest.mark.parametrize("name", RUN)
def test_every_method_runs_with_finite_metrics(name, examples):
    iteration, state, goals = start(small_config(name, program="cycle"), examples)
    state, first = iteration.cycle(state, goals)
    # No update runs before the replay holds a turn: its losses are no value, not zeros.
    assert np.all(np.isnan(first["forward/sac/critic_loss"])) and not np.any(first["forward/sac/nonfinite"])
    state, metrics = iteration.cycle(state, goals)
    for key, value in metrics.items():
        assert np.all(np.isfinite(value)), key
        assert np.shape(value) == (SEEDS,), key
    two_policies = methods.get(name).second is not None
    assert "forward/sac/critic_loss" in metrics and "forward/train/eval_measure" in metrics
    assert "forward/train/turn_end_measure" in metrics
    assert ("perturb/sac/critic_loss" in metrics) == two_policies
    assert counters.to_int(jax.tree.map(lambda x: x[0], state.train.env_steps)) == 2 * iteration.env_steps_per_cycle
    # One buffer D (Algorithm 1) holds every turn of both policies.
    assert np.all(np.asarray(state.train.forward.replay.num_segments) == (4 if two_policies else 2))
    assert not two_policies or state.train.second.replay is None
    # An episodic method draws a fresh start before every task turn, so its episode counter is one
    # cycle's steps after the second cycle; a reset-free env has counted both cycles.
    episodic = methods.get(name).resets == "episodic"
    steps = iteration.env_steps_per_cycle * (1 if episodic else 2)
    assert np.all(np.asarray(state.env.info["steps"]) == steps)


def test_each_program_compiles_once_and_both_cuts_agree(examples, caplog):
    results = {}
    for program in ("step", "cycle"):
        config = small_config("r3l_no_vae", program=program, shared_replay=False)
        iteration, state, goals = start(config, examples)
        state, _ = iteration.cycle(state, goals)
        with jax.log_compiles(True), caplog.at_level(logging.WARNING):
            caplog.clear()
            for _ in range(2):
                state, metrics = iteration.cycle(state, goals)
            compiles = [r.getMessage() for r in caplog.records if "Compiling" in r.getMessage()]
        assert compiles == [], f"{program}: retraced {compiles}"
        # The authors' layout: each policy keeps its own pool.
        for policy in (state.train.forward, state.train.second):
            assert np.all(np.asarray(policy.replay.num_segments) == 3)
        assert all(np.all(np.isfinite(v)) for v in metrics.values())
        # Algorithm 1 trains the classifier n_VICE (here 1) times after every turn: 2 a cycle.
        assert _adam_steps(state.train.forward.vice.opt_state) == 3 * 2
        results[program] = state
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5),
        results["step"].train.forward.sac.actor_params,
        results["cycle"].train.forward.sac.actor_params,
    )


def test_evaluation_changes_no_training_number(examples):
    iteration, state, goals = start(small_config("sac_state_vice_reset_free", program="cycle"), examples)
    evaluate = it.make_evaluate(iteration, SEEDS)
    plain, evaluated = copy(state), copy(state)
    for _ in range(2):
        plain, _ = iteration.cycle(plain, goals)
        result = evaluate(evaluated, jax.random.key(7))
        evaluated, _ = iteration.cycle(evaluated, goals)
    starts = len(iteration.env.eval_starts)
    assert result["eval/measure"].shape == (SEEDS, starts) and np.all(np.isfinite(result["eval/measure"]))
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), plain, evaluated))


def between_the_callbacks(hlo: str) -> list[str]:
    """The ops the compiled program runs between the C engine's launch and collection callbacks."""
    step = next(c for c in re.split(r"\n(?=\S)", hlo) if c.count("python_cpu_callback") == 2)
    lines = [line for line in step.splitlines() if "=" in line]
    first, second = (i for i, line in enumerate(lines) if "python_cpu_callback" in line)
    opcodes = (re.search(r"([\w-]+)\(%", line) for line in lines[first + 1 : second])
    return [opcode.group(1) for opcode in opcodes if opcode]


def test_overlapping_physics_and_updates_changes_no_number(examples):
    states = []
    for overlap in (True, False):
        config = small_config("sac_state_vice_reset_free", program="cycle", overlap_physics=overlap)
        iteration, state, goals = start(config, examples)
        if overlap:  # the update loop runs while the physics is in flight
            assert "while" in between_the_callbacks(iteration.cycle.lower(state, goals).compile().as_text())
        for _ in range(2):
            state, _ = iteration.cycle(state, goals)
        states.append(state)
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), *states))


def test_bad_iteration_settings_are_named():
    with pytest.raises(ValueError, match="unknown method 'nope'; valid methods: r3l"):
        small_config("nope")
    with pytest.raises(ValueError, match="unknown task"):
        dataclasses.replace(small_config("vice"), task="cube")
    with pytest.raises(ValueError, match="turn_length must be >= 1"):
        it.IterationConfig(turn_length=0)
    with pytest.raises(ValueError, match="handover_finger_reset must be >= 0, got -1"):
        small_config("r3l", handover_finger_reset=-1)


def weights(policies) -> dict:
    return {policy.name: (policy.extrinsic_weight, policy.rnd_weight) for policy in policies}


def test_reward_weights_scale_only_the_terms_a_method_gives_each_policy():
    r3l = small_config("r3l", extrinsic_weights=(2.0, 5.0), rnd_weights=(0.5, 3.0))
    assert weights(r3l.policies) == {"forward": (2.0, 0.5), "second": (0.0, 3.0)}
    assert weights(small_config("vice", rnd_weights=(4.0, 4.0)).policies) == {"forward": (1.0, 0.0)}
    with pytest.raises(ValueError, match="leave the second policy of r3l no reward"):
        small_config("r3l", rnd_weights=(1.0, 0.0))
    with pytest.raises(ValueError, match="rnd_weights must be two finite numbers"):
        small_config("r3l", rnd_weights=(1.0, float("inf")))


def test_each_policy_spec_joins_its_methods_row_and_the_runs_weights():
    task, perturbation = small_config("r3l", rnd_weights=(0.0, 1.0)).policies
    # The weight turns a term off; the RND pair the row gives the task policy is still its own.
    assert task.owns_classifier and task.owns_rnd and task.rnd_weight == 0.0
    assert (perturbation.name, perturbation.extrinsic, perturbation.owns_classifier) == ("second", "none", False)
    task, reset = small_config("reset_controller_vae").policies
    assert (reset.name, reset.goal, reset.owns_classifier, reset.owns_rnd) == ("second", "reset", True, False)
    # The second policy's metrics keep the names runs have always logged them under.
    assert [policy.metrics_prefix for policy in (task, reset)] == ["forward", "perturb"]


class Recorder:
    """Pieces that only say what ran: the cycle's control flow, with no program behind it."""

    def __init__(self):
        self.ran = []

    def record(self, what: str, metrics: dict):
        self.ran.append(what)
        return metrics

    def pieces(self) -> it.Pieces:
        def mean(metrics):
            return {name: np.mean([m[name] for m in metrics]) for name in metrics[0]}

        def repeat(step, run, times):
            metrics = []
            for _ in range(times):
                run, step_metrics = step(run)
                metrics.append(step_metrics)
            return run, mean(metrics)

        return it.Pieces(
            begin_turn=lambda run, name: self.record(f"begin {name}", run),
            env_step=lambda run, name: (run, self.record(f"step {name}", {"steps": 1.0})),
            end_turn=lambda run, name: (run, self.record(f"end {name}", {"turn_end_measure": 0.5})),
            classifier_training_step=lambda run, goals: (run, self.record("classifiers", {"vice/loss": 2.0})),
            repeat=repeat,
            mean=mean,
        )


@pytest.mark.parametrize("cadence", ["turn", "cycle"])
def test_a_cycle_runs_each_policys_turn_and_trains_the_classifiers_at_their_cadence(cadence):
    recorder = Recorder()
    config = dataclasses.replace(small_config("r3l", vice_cadence=cadence), vice_steps=2)
    _, metrics = it.run_cycle(config, recorder.pieces(), None, None)
    after_the_turn = ["classifiers"] * 2 if cadence == "turn" else []
    forward = ["begin forward", *["step forward"] * H, "end forward", *after_the_turn]
    assert recorder.ran == [*forward, "begin second", *["step second"] * H, "end second", "classifiers", "classifiers"]
    turn_ends = {"forward/turn_end_measure": 0.5, "perturb/turn_end_measure": 0.5}
    assert metrics == {"forward/steps": 1.0, "perturb/steps": 1.0, **turn_ends, "vice/loss": 2.0}
    no_classifier = Recorder()
    it.run_cycle(small_config("sac_true"), no_classifier.pieces(), None, None)
    assert no_classifier.ran == ["begin forward", *["step forward"] * H, "end forward"]


def test_an_env_step_writes_its_turn_and_updates_only_once_a_turn_is_stored():
    config = small_config("sac_state_vice_reset_free", updates_per_step=2)
    parts = it.build_parts(config, seeds_per_device=1)
    step = jax.jit(functools.partial(it.env_step, parts, name="forward"))
    start = it.init_run(parts, jax.random.key(0), None)
    run, metrics = step(start)
    assert int(run.turn_step) == 1 and counters.to_int(run.train.env_steps) == config.num_envs
    seen = it.observe(config, parts.networks, start.env, None)
    np.testing.assert_array_equal(run.segment.observations["state"][0], seen["state"])
    assert np.any(run.segment.transitions["action"][0] != 0) and not np.any(run.segment.transitions["action"][1:])
    # An empty replay: no update ran, and its losses are no value.
    assert counters.to_int(run.train.grad_steps) == 0 and np.isnan(metrics["sac/critic_loss"])
    for _ in range(H - 1):
        run, _ = step(run)
    run, end_metrics = it.end_turn(parts, run, "forward")
    assert int(run.train.forward.replay.num_segments) == 1 and int(run.turn_step) == 0
    assert end_metrics["train/turn_end_measure"] == pytest.approx(float(np.mean(run.env.metrics["eval_measure"])))
    run, metrics = step(run)
    assert counters.to_int(run.train.grad_steps) == 2 and np.isfinite(metrics["sac/critic_loss"])


def test_train_throughput_names_each_variant_by_what_it_sets():
    from benchmarks.train_throughput import conv_name

    cell = {"conv_impl": "patches", "conv_dtype": "float32", "reward_obs": "latent"}
    assert conv_name(cell) == "patches float32, rewards on latents"
    settings = ("iteration.reward_obs=pixels", "iteration.learner.sac.batch_size=64")
    pixels = {**cell, "reward_obs": "pixels", "settings": settings}
    assert conv_name(pixels) == "patches float32, reward_obs=pixels, sac.batch_size=64"


def test_train_throughput_counts_a_parts_flops_as_xla_does():
    from benchmarks.train_throughput import xla_gflop

    m, k, n = 64, 32, 16
    matmul = jax.jit(jnp.matmul).lower(jnp.ones((m, k)), jnp.ones((k, n))).compile()
    assert xla_gflop(matmul) == pytest.approx(2 * m * k * n / 1e9)


def test_train_throughput_summary_sets_vmapped_seeds_against_one_run_per_seed():
    from benchmarks.train_throughput import summary_lines

    def row(seeds, program, rate, overlap="on"):
        return {
            "seeds": seeds,
            "conv_impl": "patches",
            "conv_dtype": "float32",
            "overlap_physics": overlap,
            "program": program,
            "env_steps_per_s_per_seed": rate,
        }

    rows = [row(1, "cycle", 30.0), row(1, "step", 20.0), row(10, "cycle", 8.0), row(10, "step", 4.0)]
    lines = summary_lines([*rows, row(10, "cycle", 5.0, overlap="off")])
    assert lines == [
        "10 seed(s), patches float32 convs, cycle: the physics overlapped with the updates is 1.60x the physics "
        "before them",
        "1 seed(s), patches float32, overlap on: one program is 1.50x the Python-driven loop",
        "10 seed(s), patches float32, overlap on: one program is 2.00x the Python-driven loop",
        "10 seeds in one program, patches float32, overlap on: 4.00x the env steps/s of 10 Python-driven runs of one "
        "seed each, run one after another (the authors' structure)",
    ]


def _adam_steps(optimizer_state) -> int:
    """Steps an optax Adam state has taken (the same on every seed here)."""
    return int(np.asarray(optimizer_state[0].count)[0])


def test_rewards_on_latents_and_a_classifier_trained_once_a_cycle(examples):
    config = dataclasses.replace(small_config("r3l", reward_obs="latent", vice_cadence="cycle"), vice_steps=2)
    iteration, state, goals = start(config, examples)
    state, _ = iteration.cycle(state, goals)
    state, metrics = iteration.cycle(state, goals)
    assert all(np.all(np.isfinite(v)) for v in metrics.values())
    assert _adam_steps(state.train.forward.vice.opt_state) == 2 * 2  # n_VICE once per cycle, not per turn
    # No learner reads pixels after the VAE: the replay keeps none, and RND and VICE have no convs.
    assert set(state.train.forward.replay.observations) == {"latent", "claw_qpos", "last_action"}
    for params in (state.train.forward.rnd.predictor_params, state.train.forward.vice.params):
        assert not any("Conv" in jax.tree_util.keystr(path) for path, _ in jax.tree_util.tree_leaves_with_path(params))
    assert iteration.learner.vice_obs.vector_dims == (("latent", iteration.learner.vae.latent_dim),)
    # The goal images are encoded once, by the frozen VAE the seeds share, into what the classifier reads.
    one_vae = jax.tree.map(lambda x: x[0], state.train.vae)
    pixels = it.goal_observations(config.method_spec, examples)["pixels"]
    encode = jax.jit(functools.partial(vae.encode, iteration.networks.vae))
    np.testing.assert_array_equal(goals.forward["latent"], encode(one_vae.params, pixels))
    assert set(goals.forward) == {"latent"}
    with pytest.raises(ValueError, match="give them the goals `classifier_goals` makes"):
        iteration.cycle(state, it.GoalExamples({"pixels": pixels}, None))
    # A method with no VAE has no latent to read: its classifier keeps the pixels.
    assert not small_config("vice", reward_obs="latent").rewards_read_latent


def test_a_free_object_run_logs_where_the_object_is(examples):
    config = dataclasses.replace(
        small_config("sac_state_true_reset_free"), task="free_object", learner=tiny(it.default_learner("free_object"))
    )
    iteration, state, goals = start(config, examples)  # no classifier: the valve's examples go unused
    state, metrics = iteration.cycle(state, goals)
    distance, yaw_error = metrics["forward/train/goal_distance"], metrics["forward/train/yaw_error"]
    assert np.all(distance > 0) and np.all((yaw_error > 0) & (yaw_error <= np.pi))
    assert np.all((metrics["forward/train/at_wall"] >= 0) & (metrics["forward/train/at_wall"] <= 1))
    assert envs.TASKS["valve"].diagnostics({}) == {}  # the other tasks log none


def test_unknown_choices_of_the_iteration_are_named():
    with pytest.raises(ValueError, match="vice_cadence must be one of turn, cycle, got 'epoch'"):
        small_config("r3l", vice_cadence="epoch")
    with pytest.raises(ValueError, match="reward_obs must be one of pixels, latent"):
        small_config("r3l", reward_obs="state")


def test_a_handover_finger_reset_brings_the_claw_to_its_reset_pose_before_every_turn(examples):
    """Every turn starts with the claw settled at its commanded reset pose, wherever the last turn
    left it; those steps are not counted. Off, a turn starts where the last one ended."""
    turns, env_steps = {}, {}
    for reset_steps in (0, 15):
        iteration, state, goals = start(small_config("sac_true", handover_finger_reset=reset_steps), examples)
        for _ in range(2):
            state, _ = iteration.cycle(state, goals)
        turns[reset_steps] = {
            k: np.asarray(v)[:, :2, ..., 0, :] for k, v in state.train.forward.replay.observations.items()
        }
        env_steps[reset_steps] = counters.to_int(jax.tree.map(lambda x: x[0], state.train.env_steps))
    off, on = turns[0]["claw_qpos"], turns[15]["claw_qpos"]
    np.testing.assert_array_equal(off[:, 1, 0], off[:, 0, H])
    # Settled under gravity a few hundredths of a radian below the pose the servos command.
    np.testing.assert_allclose(on[:, :, 0], np.broadcast_to(dclaw.RESET_POSE, on[:, :, 0].shape), atol=0.05)
    np.testing.assert_allclose(on[:, 1, 0], on[:, 0, 0], atol=1e-3)
    assert np.abs(on[:, 0, H] - dclaw.RESET_POSE).max() > 0.3  # the policy moved the claw in between
    np.testing.assert_allclose(turns[15]["last_action"][:, 1, 0], np.broadcast_to(dclaw.RESET_ACTION, (SEEDS, 9)))
    assert env_steps[0] == env_steps[15] == 2 * H
