"""Replay: layout and byte size, wrap-around, dtypes kept, next observation without duplicated
frames, uniform sampling (chi-square), vmap over seeds, and clear errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from r3l_jax.replay import make_replay

H, E = 3, 2
OBS = {"pixels": jnp.zeros((4, 4, 3), jnp.uint8), "claw_qpos": jnp.zeros(9)}
TRANSITION = {"action": jnp.zeros(9)}


def segment(value):
    """Segment number `value`: every frame's pixels hold 10 * value + step (per env offset)."""
    steps = jnp.arange(H + 1)[:, None] + 10 * value + 100 * jnp.arange(E)[None]
    pixels = jnp.broadcast_to(steps[..., None, None, None], (H + 1, E, 4, 4, 3)).astype(jnp.uint8)
    qpos = jnp.broadcast_to(steps[..., None], (H + 1, E, 9)).astype(jnp.float32)
    action = jnp.broadcast_to(steps[:H, :, None], (H, E, 9)).astype(jnp.float32)
    return {"pixels": pixels, "claw_qpos": qpos}, {"action": action}


@pytest.fixture(scope="module")
def replay():
    return make_replay(OBS, TRANSITION, capacity=4 * H * E + 1, segment_length=H, num_envs=E)


def test_layout_and_bytes_reported_before_allocation(replay):
    assert replay.capacity_segments == 4 and replay.capacity == 4 * H * E
    per_obs, per_transition = 4 * 4 * 3 + 9 * 4, 9 * 4
    assert replay.nbytes == 4 * E * ((H + 1) * per_obs + H * per_transition)
    assert "MiB per seed" in replay.describe()


def test_wrap_around_and_dtypes(replay):
    state = replay.init()
    add = jax.jit(replay.add)
    for value in range(6):
        state = add(state, *segment(value))
    assert int(state.num_segments) == 4 and int(state.write_index) == 6 % 4
    # Slots 0 and 1 now hold segments 4 and 5, slots 2 and 3 segments 2 and 3.
    firsts = state.observations["pixels"][:, 0, 0, 0, 0, 0]
    np.testing.assert_array_equal(firsts, [40, 50, 20, 30])
    assert state.observations["pixels"].dtype == jnp.uint8 and state.transitions["action"].dtype == jnp.float32
    assert int(replay.size(state)) == replay.capacity


def test_next_obs_is_the_following_frame(replay):
    state = replay.add(replay.init(), *segment(1))
    batch = replay.sample(state, jax.random.key(0), 64)
    assert batch["obs"]["pixels"].dtype == jnp.uint8 and batch["obs"]["pixels"].shape == (64, 4, 4, 3)
    np.testing.assert_array_equal(batch["next_obs"]["claw_qpos"], batch["obs"]["claw_qpos"] + 1)
    np.testing.assert_array_equal(batch["action"], batch["obs"]["claw_qpos"])


def test_sampling_is_uniform_chi_square(replay):
    state = replay.init()
    for value in range(4):
        state = replay.add(state, *segment(value))
    segment_i, step, env = replay.sample_indices(state, jax.random.key(1), 24_000)
    cells = np.asarray((segment_i * H + step) * E + env)
    counts = np.bincount(cells, minlength=replay.capacity)
    expected = len(cells) / replay.capacity
    chi2 = np.sum((counts - expected) ** 2 / expected)
    # 23 degrees of freedom: the 0.999 quantile is 49.7.
    assert chi2 < 49.7, chi2


def test_partly_filled_samples_only_written_segments(replay):
    state = replay.add(replay.init(), *segment(7))
    segment_i, _, _ = replay.sample_indices(state, jax.random.key(2), 500)
    assert int(segment_i.max()) == 0


def test_vmapped_over_seeds(replay):
    seeds = 3
    state = replay.init((seeds,))
    obs, transitions = segment(1)
    stacked = jax.tree.map(lambda x: jnp.stack([x + i for i in range(seeds)]), (obs, transitions))
    state = jax.jit(jax.vmap(replay.add))(state, *stacked)
    batch = jax.vmap(lambda s, k: replay.sample(s, k, 16))(state, jax.random.split(jax.random.key(3), seeds))
    assert batch["obs"]["pixels"].shape == (seeds, 16, 4, 4, 3)
    offsets = np.asarray(batch["action"] - batch["obs"]["claw_qpos"])
    np.testing.assert_array_equal(offsets, 0)
    stored = np.unique(np.asarray(obs["claw_qpos"][:H]))
    for i in range(seeds):  # each seed samples its own buffer, which holds the segment plus i
        assert np.isin(np.asarray(batch["obs"]["claw_qpos"][i]) - i, stored).all()


def test_bad_inputs_raise_clear_errors(replay):
    with pytest.raises(ValueError, match="below one segment"):
        make_replay(OBS, TRANSITION, capacity=H * E - 1, segment_length=H, num_envs=E)
    with pytest.raises(ValueError, match="GiB are available"):
        make_replay(OBS, TRANSITION, capacity=10**12, segment_length=H, num_envs=E, memory_bytes=2**30)
    obs, transitions = segment(0)
    with pytest.raises(ValueError, match="replay observations"):
        jax.jit(replay.add)(replay.init(), dict(obs, pixels=obs["pixels"].astype(jnp.float32)), transitions)
    with pytest.raises(ValueError, match="replay transitions"):
        replay.add(replay.init(), obs, {"action": transitions["action"][:, :, :4]})


def test_n_step_samples_stop_at_the_end_of_the_turn(replay):
    state = jax.jit(replay.add)(replay.init(), *segment(0))
    batch = replay.sample(state, jax.random.key(3), 256, n_step=2)
    qpos = np.asarray(batch["obs"]["claw_qpos"][:, 0])
    step = qpos % 10  # the step within the turn, 0 .. H - 1
    steps = np.asarray(batch["steps"])
    np.testing.assert_array_equal(steps, np.minimum(2, H - step))
    np.testing.assert_array_equal(np.asarray(batch["next_obs"]["claw_qpos"][:, 0]), qpos + steps)
    later = batch["later"]
    assert later["obs"]["claw_qpos"].shape == (1, 256, 9) and later["action"].shape == (1, 256, 9)
    np.testing.assert_array_equal(np.asarray(later["valid"][0]), step + 1 < H)
    # A step past the turn's end repeats its last step (and is masked out of the return).
    np.testing.assert_array_equal(
        np.asarray(later["obs"]["claw_qpos"][0, :, 0]), np.minimum(qpos + 1, qpos - step + H - 1)
    )
    np.testing.assert_array_equal(np.asarray(later["action"][0, :, 0]), np.minimum(qpos + 1, qpos - step + H - 1))
    assert set(step) == set(range(H))
    assert "later" not in replay.sample(state, jax.random.key(3), 8)
