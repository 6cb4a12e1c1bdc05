"""The D'Claw tasks as pure, jit/vmap/scan-able, reset-free environments."""

import dataclasses
import itertools
import subprocess
import sys
from importlib import metadata

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import dclaw, free_object, scripted
from envs.scene import FAST, build_model

TASK_NAMES = list(envs.TASKS)
OBJECT_STATE_SIZE = {"valve": 1, "beads": 4, "free_object": 3}
STATE_OBS_SIZE = {"valve": 20, "beads": 22, "free_object": 22}
NUM_EVAL_STARTS = {"valve": 8, "beads": 8, "free_object": 15}


@pytest.fixture(scope="module", params=TASK_NAMES)
def env(request):
    """Without pixels: these tests are about dynamics, and rendering would dominate their time."""
    return envs.load(request.param, physics="c", image_size=None)


def rollout(env, state, actions):
    """Scan `actions` (steps, ..., 9) through `env`, vmapped over any leading batch axis of state."""
    step = env.step
    for _ in range(actions.ndim - 2):
        step = jax.vmap(step)
    return jax.lax.scan(lambda s, a: (step(s, a), s), state, actions)


def test_mujoco_and_mjx_are_a_matching_pair():
    assert metadata.version("mujoco") == metadata.version("mujoco-mjx") == mujoco.__version__


@pytest.mark.parametrize("name", TASK_NAMES)
def test_declared_shapes_and_dtypes(name):
    env = envs.load(name, physics="c", image_size=16, supersample=2)
    state = jax.jit(env.reset)(jax.random.key(0))
    state = jax.jit(jax.vmap(env.step))(jax.tree.map(lambda x: x[None], state), jnp.zeros((1, 9)))
    state = jax.tree.map(lambda x: x[0], state)
    assert state.obs["pixels"].shape == (16, 16, 3) and state.obs["pixels"].dtype == jnp.uint8
    assert len(np.unique(np.asarray(state.obs["pixels"]).reshape(-1, 3), axis=0)) > 10, "a blank image"
    assert state.obs["claw_qpos"].shape == (9,) and state.obs["claw_qpos"].dtype == jnp.float32
    assert state.obs["last_action"].shape == (9,) and state.obs["last_action"].dtype == jnp.float32
    assert state.metrics["state_obs"].shape == (STATE_OBS_SIZE[env.name],) == (env.state_obs_size,)
    assert state.reward.shape == () and state.metrics["success"].dtype == jnp.bool_
    assert env.task.object_state_size == OBJECT_STATE_SIZE[env.name]
    assert state.physics.qpos.shape == (env.mj_model.nq,) and state.physics.qvel.shape == (env.mj_model.nv,)
    assert set(state.obs) == {"pixels", "claw_qpos", "last_action"}, "object state must never enter the observation"


def object_in_bounds(name, object_qpos):
    if name == "valve":
        return np.all(np.isfinite(object_qpos))
    if name == "beads":
        centres = object_qpos + np.asarray(envs.beads.NOMINAL_X)
        return np.all(np.abs(centres) <= envs.beads.CENTRE_LIMIT + 0.003)
    inside = np.abs(object_qpos[..., :2]) <= free_object.WALL_FACE
    return np.all(inside) and np.all((object_qpos[..., 2] > 0) & (object_qpos[..., 2] < 0.3))


def test_two_thousand_random_steps_stay_finite_and_in_bounds(env):
    batch, steps = 8, 2000
    states = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), batch))
    actions = jax.random.uniform(jax.random.key(1), (steps, batch, 9), minval=-1, maxval=1)
    final, trajectory = jax.jit(lambda s, a: rollout(env, s, a))(states, actions)
    qpos = np.asarray(trajectory.physics.qpos)
    assert np.all(np.isfinite(qpos)) and np.all(np.isfinite(np.asarray(trajectory.physics.qvel)))
    assert not np.any(np.asarray(trajectory.metrics["physics_diverged"]))
    assert object_in_bounds(env.name, qpos[..., dclaw.NUM_JOINTS :])
    # Reset-free: the env never goes back to its start on its own.
    assert np.all(np.asarray(final.info["steps"]) == steps)


def geom_name(model, geom: int) -> str:
    return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, geom)


def finger_of(model, geom: int) -> str | None:
    prefix = geom_name(model, geom).split("_")[0]
    return prefix if prefix in dclaw.FINGERS else None


def colliding_geom_pairs(model) -> list[tuple[int, int]]:
    """Geom pairs that the real claw and scene keep apart, found from the model alone: visible geoms
    (invisible ones stand in for visible ones in contacts) of different bodies, not both fixed to the
    world, not of one finger, and not the beads' rod (fingers and beads pass through it, as in the
    authors' model)."""
    solid = [g for g in range(model.ngeom) if model.geom_rgba[g, 3] > 0 and geom_name(model, g) != "rod"]
    pairs = []
    for a, b in itertools.combinations(solid, 2):
        body_a, body_b = model.geom_bodyid[a], model.geom_bodyid[b]
        fixed = model.body_weldid[body_a] == 0 and model.body_weldid[body_b] == 0
        same_finger = finger_of(model, a) is not None and finger_of(model, a) == finger_of(model, b)
        if body_a != body_b and not fixed and not same_finger:
            pairs.append((a, b))
    return pairs


def deepest_overlaps(model, qposes: np.ndarray, pairs: list[tuple[int, int]]) -> np.ndarray:
    """Per pair, the deepest overlap (m, 0 if never) of its two geoms over the states `qposes`."""
    data = mujoco.MjData(model)
    deepest = np.zeros(len(pairs))
    for qpos in qposes:
        data.qpos[:] = qpos
        mujoco.mj_kinematics(model, data)
        overlaps = [-mujoco.mj_geomDistance(model, data, a, b, 0.0, None) for a, b in pairs]
        deepest = np.maximum(deepest, overlaps)
    return deepest


def overlap_report(model, pairs, deepest, limit: float) -> list[str]:
    return [
        f"{geom_name(model, a)}/{geom_name(model, b)} {1e3 * depth:.1f} mm"
        for (a, b), depth in zip(pairs, deepest)
        if depth > limit
    ]


HELD_STEPS = 5  # each random command is held this long, so the joints reach the ends of their ranges


def test_random_actions_overlap_no_colliding_geoms_by_more_than_1_5_mm(env):
    """8 envs x 400 control steps (80 random commands held 5 steps each) from random object starts;
    every colliding pair is measured after every control step."""
    batch, steps = 8, 400
    keys = jax.random.split(jax.random.key(0), batch)
    states = jax.vmap(env.reset_to)(keys, jax.vmap(env.task.sample_start)(keys))
    commands = jax.random.uniform(jax.random.key(1), (steps // HELD_STEPS, batch, 9), minval=-1, maxval=1)
    _, trajectory = jax.jit(lambda s, a: rollout(env, s, a))(states, jnp.repeat(commands, HELD_STEPS, axis=0))
    qposes = np.asarray(trajectory.physics.qpos[1:]).reshape(-1, env.mj_model.nq)  # every state but the start
    pairs = colliding_geom_pairs(env.mj_model)
    deepest = deepest_overlaps(env.mj_model, qposes, pairs)
    assert not overlap_report(env.mj_model, pairs, deepest, 1.5e-3)


def test_sampled_claw_poses_bring_only_paired_geoms_together(env):
    """2,560 claw poses, joints uniform within their command ranges widened by 0.3 rad (more than
    contacts push a joint past its command), and the straight pose, where the tips are lowest; the
    object at random starts: a colliding pair with no contact pair never touches, so the scene's
    pairs cover every contact the claw can make."""
    model = env.mj_model
    declared = {frozenset(pair) for pair in zip(model.pair_geom1, model.pair_geom2)}
    unpaired = [
        (a, b)
        for a, b in colliding_geom_pairs(model)
        if frozenset((a, b)) not in declared and (finger_of(model, a) or finger_of(model, b))
    ]
    reach = np.tile([dclaw.CTRL_LIMITS[0], *dclaw.COMMAND_HALF_RANGE[1:3]], 3) + 0.3
    rng = np.random.default_rng(0)
    claw = np.concatenate([np.zeros((1, 9)), rng.uniform(-reach, reach, (2559, 9))])
    keys = jax.random.split(jax.random.key(0), len(claw))
    objects = np.asarray(jax.vmap(lambda k: env.task.object_qpos(env.task.sample_start(k)))(keys))
    deepest = deepest_overlaps(model, np.concatenate([claw, objects], axis=1), unpaired)
    assert not overlap_report(model, unpaired, deepest, 0.0)


def test_the_object_contact_set_is_the_model_before_the_claw_collided():
    for task in envs.TASKS.values():
        old, new = (build_model(task.scene, FAST, contacts) for contacts in ("object", "claw"))
        assert old.npair == len(task.scene.pairs)
        assert new.npair == old.npair + len(dclaw.finger_pairs()) + len(task.scene.obstacle_pairs)


def test_a_pair_naming_a_missing_geom_fails_at_build_time():
    scene = dataclasses.replace(envs.TASKS["valve"].scene, obstacle_pairs=(("FF_tip", "valve_stnad"),))
    with pytest.raises(ValueError, match="geoms the scene does not have: valve_stnad"):
        build_model(scene, FAST)


def test_same_key_same_trajectory(env):
    actions = jax.random.uniform(jax.random.key(2), (30, 9), minval=-1, maxval=1)
    run = jax.jit(lambda key: rollout(env, env.reset(key), actions)[0].physics.qpos)
    np.testing.assert_array_equal(run(jax.random.key(3)), run(jax.random.key(3)))


def test_rate_limit_moves_each_target_at_most_0_15_rad_per_step():
    qpos = jnp.asarray(dclaw.RESET_POSE)
    ctrl, clean, non_finite = dclaw.action_to_ctrl(jnp.ones(9), qpos)
    np.testing.assert_allclose(np.abs(ctrl - qpos), np.full(9, 0.15), atol=1e-6)
    assert not non_finite and np.all(clean == 1)
    small = jnp.asarray(dclaw.RESET_POSE / dclaw.COMMAND_HALF_RANGE) + 0.01
    ctrl, _, _ = dclaw.action_to_ctrl(small, qpos)
    np.testing.assert_allclose(ctrl, small * dclaw.COMMAND_HALF_RANGE, atol=1e-6)


def test_joints_follow_the_rate_limited_servos(env):
    actions = jnp.tile(jnp.array([1.0, 1.0, -1.0] * 3), (30, 1))
    _, trajectory = jax.jit(lambda s: rollout(env, s, actions))(env.reset(jax.random.key(0)))
    claw = np.asarray(trajectory.obs["claw_qpos"])
    assert np.abs(np.diff(claw, axis=0)).max() <= 0.2  # 0.15 rad targets plus servo overshoot


def test_non_finite_actions_never_reach_the_actuators(env):
    state = env.reset(jax.random.key(0))
    bad = jnp.array([jnp.nan, jnp.inf, -jnp.inf, 0.5, 0, 0, 0, 0, 0], jnp.float32)
    after = jax.jit(env.step)(state, bad)
    assert after.metrics["nan_action"]
    assert np.all(np.isfinite(np.asarray(after.physics.qpos)))
    np.testing.assert_array_equal(after.obs["last_action"], jnp.array([0, 0, 0, 0.5, 0, 0, 0, 0, 0]))
    assert not jax.jit(env.step)(state, jnp.zeros(9)).metrics["nan_action"]


def scripted_travel(env, steps=120):
    start = env.reset(jax.random.key(0))
    final, _ = jax.jit(lambda s: rollout(env, s, jnp.asarray(scripted.finger_sweep(steps))))(start)
    return np.asarray(final.physics.qpos - start.physics.qpos)[dclaw.NUM_JOINTS :]


def test_scripted_sweep_turns_the_valve():
    assert abs(scripted_travel(envs.load("valve", physics="c", image_size=None))[0]) > 0.5


def test_scripted_sweep_moves_beads():
    assert np.abs(scripted_travel(envs.load("beads", physics="c", image_size=None))).max() > 0.01


def test_scripted_sweep_pushes_the_free_object():
    travel = scripted_travel(envs.load("free_object", physics="c", image_size=None))
    rotation = abs(float(free_object.yaw_of(jnp.asarray([1.0, 0, 0, 0]) + travel[3:7])))
    assert np.linalg.norm(travel[:2]) > 0.005 or rotation > 0.2


def test_evaluation_starts_are_valid(env):
    starts = env.eval_starts
    assert starts.shape == (NUM_EVAL_STARTS[env.name], OBJECT_STATE_SIZE[env.name])
    assert np.any(np.all(np.isclose(starts, env.task.goal), axis=1)), "the goal is an evaluation start"
    data = mujoco.MjData(env.mj_model)
    for start in starts:
        state = env.reset_to(jax.random.key(0), start)
        data.qpos[:] = np.asarray(state.physics.qpos)
        mujoco.mj_forward(env.mj_model, data)
        assert data.ncon == 0 or data.contact.dist[: data.ncon].min() > -5e-4, f"{start} penetrates"
        assert object_in_bounds(env.name, np.asarray(state.physics.qpos[dclaw.NUM_JOINTS :]))
        measured = np.asarray(env.task.measures(state.physics.qpos[dclaw.NUM_JOINTS :])["eval_measure"])
        assert np.isfinite(measured)


def test_goal_is_success_and_measure_zero(env):
    state = env.reset_to(jax.random.key(0), env.task.goal)
    assert state.metrics["success"]
    assert float(state.metrics["eval_measure"]) < 1e-5


def test_angles_wrap_into_zero_pi():
    env = envs.load("valve", physics="c", image_size=None)
    measure = jax.vmap(lambda a: env.task.measures(a[None])["eval_measure"])
    angles = jnp.array([-jnp.pi / 2 + 2 * jnp.pi, -jnp.pi / 2 - 4 * jnp.pi, jnp.pi / 2, 7.0])
    np.testing.assert_allclose(measure(angles), [0, 0, np.pi, abs(np.angle(np.exp(1j * (7 + np.pi / 2))))], atol=1e-5)


def test_bead_start_distribution_is_valid():
    samples = np.asarray(jax.vmap(envs.beads.sample_start)(jax.random.split(jax.random.key(0), 2000)))
    centres = samples + np.asarray(envs.beads.NOMINAL_X)
    assert np.all(np.diff(centres, axis=1) >= 2 * envs.beads.RADIUS - 1e-6)
    assert np.all(np.abs(centres) <= envs.beads.CENTRE_LIMIT + 1e-6)
    assert centres[:, 0].min() < -0.095 and centres[:, 3].max() > 0.095


def test_engines_agree_on_scripted_actions():
    """MJX and the C engine integrate the same model; float32 contact solves drift slowly apart, so
    the check covers 10 control steps (1 s) of the gait, to 2 mm / 0.02 rad."""
    actions = jnp.asarray(scripted.finger_sweep(10))
    for name in TASK_NAMES:
        runs = []
        for engine in ("c", "mjx"):
            env = envs.load(name, physics=engine, image_size=None)
            final_qpos = jax.jit(lambda s, env=env: rollout(env, s, actions)[0].physics.qpos)
            runs.append(final_qpos(env.reset(jax.random.key(0))))
        np.testing.assert_allclose(runs[0], runs[1], atol=2e-2, err_msg=name)
        np.testing.assert_allclose(runs[0][dclaw.NUM_JOINTS :], runs[1][dclaw.NUM_JOINTS :], atol=2e-3, err_msg=name)


def test_step_compiles_once():
    env = envs.load("valve", physics="c", image_size=16, supersample=1)
    chex.clear_trace_counter()  # it counts by source: a rerun in this process would count again

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(state, action):
        return env.step(state, action)

    state = env.reset(jax.random.key(0))
    for i in range(3):
        state = step(state, jnp.full(9, 0.1 * i))


def test_unknown_task_lists_the_valid_ones():
    with pytest.raises(ValueError, match="valid tasks: valve, beads, free_object"):
        envs.load("door")


def test_unknown_override_lists_the_valid_ones():
    with pytest.raises(ValueError, match="unknown override.*frame_skip.*valid: contacts, image_size, num_envs"):
        envs.load("valve", frame_skip=5)
    with pytest.raises(ValueError, match="unknown contact set 'fingers'"):
        envs.load("valve", contacts="fingers")
    with pytest.raises(ValueError, match="unknown physics engine"):
        envs.load("valve", physics="bullet")
    with pytest.raises(ValueError, match="image_size must be one of"):
        envs.load("valve", image_size=48)


def test_bad_actions_fail_at_trace_time(env):
    state = env.reset(jax.random.key(0))
    with pytest.raises(ValueError, match=r"action must have shape \(9,\)"):
        jax.jit(env.step)(state, jnp.zeros(8))
    with pytest.raises(TypeError, match="float"):
        jax.jit(env.step)(state, jnp.zeros(9, jnp.int32))
    with pytest.raises(ValueError, match="object_state must have shape"):
        env.reset_to(jax.random.key(0), jnp.zeros(OBJECT_STATE_SIZE[env.name] + 1))


@pytest.mark.parametrize("num_threads", [1, 3, 16])
def test_c_engine_thread_pool_of_any_size_steps_any_batch(num_threads):
    env = envs.load("valve", physics="c", num_threads=num_threads, image_size=None)
    reference = envs.load("valve", physics="c", num_threads=1, image_size=None)
    for batch in (1, 2, 5):
        states = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), batch))
        actions = jnp.tile(jnp.asarray(scripted.finger_sweep(1)), (batch, 1))
        pooled, serial = (jax.jit(jax.vmap(e.step))(states, actions).physics.qpos for e in (env, reference))
        np.testing.assert_array_equal(pooled, serial)


@pytest.mark.parametrize("engine, in_flight", [("c", 2), ("mjx", 1)])
def test_launched_steps_finish_as_whole_steps_in_any_order(engine, in_flight):
    """The C engine with two steps in flight, finished in reverse order. MJX, whose launch computes
    the whole step, with one: each copy of its step in a program costs most of a minute of compile."""
    env = envs.load("valve", physics=engine, image_size=None)
    states = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), 2))
    actions = [jnp.full((2, 9), -0.5), jnp.full((2, 9), 0.5)][:in_flight]

    def launched_then_finished(states):
        launched = [jax.vmap(env.launch_step)(states, action) for action in actions]
        return [jax.vmap(env.finish_step)(one).physics.qpos for one in reversed(launched)][::-1]

    step = jax.jit(jax.vmap(env.step))
    whole = [step(states, action).physics.qpos for action in actions]
    for a, b in zip(jax.jit(launched_then_finished)(states), whole, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(whole[-1], states.physics.qpos)
    assert in_flight == 1 or not np.array_equal(whole[0], whole[1])


def test_auto_engine_follows_the_recorded_crossover():
    from envs.physics import MJX_CROSSOVER_BATCH, choose_engine

    assert choose_engine("auto", 1_000_000, "cpu") == "c"
    crossover = MJX_CROSSOVER_BATCH["gpu"]
    assert choose_engine("auto", crossover - 1, "gpu") == "c"
    assert choose_engine("auto", crossover, "gpu") == "mjx"
    assert choose_engine("mjx", 1, "cpu") == "mjx"


def test_importing_the_project_prints_nothing():
    """No third-party notice a user cannot act on (MJX's, about its optional warp backend)."""
    imports = "import envs, r3l_jax.iteration, experiments.train"
    result = subprocess.run([sys.executable, "-c", imports], capture_output=True, text=True, check=True)
    assert (result.stdout, result.stderr) == ("", "")
