"""RND: the authors' target initialisation, a frozen target, the loss by hand, and novelty that
falls on trained states while staying high on unseen ones."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.synthetic_images import clock_hand_images
from r3l_jax import rnd
from r3l_jax.config import Config, pixel_obs_spec, tiny
from r3l_jax.running_stats import init_running_scale

CONFIG = tiny(Config(obs=pixel_obs_spec(16)))
JIT_OR_NOT = pytest.mark.parametrize("transform", [lambda f: f, jax.jit], ids=["eager", "jit"])


def observations(key, n, angle_range):
    pixels, _ = clock_hand_images(key, n, 16, angle_range=angle_range)
    return {"pixels": pixels, "claw_qpos": jnp.zeros((n, 9)), "last_action": jnp.zeros((n, 9))}


def test_target_is_redrawn_from_normal_and_stays_frozen():
    config = dataclasses.replace(CONFIG, rnd=dataclasses.replace(CONFIG.rnd, hidden=(256,), embedding_dim=64))
    networks = rnd.make_networks(config)
    state = jax.jit(lambda key: rnd.init(networks, config, key))(jax.random.key(0))
    values = np.concatenate([np.ravel(x) for x in jax.tree.leaves(state.target_params)])
    assert abs(values.mean()) < 0.01 and abs(values.std() - 0.1) < 0.005
    biases = [x for path, x in jax.tree_util.tree_leaves_with_path(state.target_params) if "bias" in str(path)]
    assert all(float(jnp.abs(b).max()) > 0 for b in biases)  # biases are redrawn too
    new_state, _, _ = jax.jit(rnd.make_update(networks, config))(state, observations(jax.random.key(1), 8, (-1, 1)))
    assert all(jax.tree.leaves(jax.tree.map(jnp.array_equal, state.target_params, new_state.target_params)))
    assert not all(jax.tree.leaves(jax.tree.map(jnp.array_equal, state.predictor_params, new_state.predictor_params)))


@JIT_OR_NOT
def test_loss_matches_hand_computation(transform):
    networks = rnd.make_networks(CONFIG)
    state = rnd.init(networks, CONFIG, jax.random.key(0))
    obs = observations(jax.random.key(1), 5, (-1, 1))
    loss, error = transform(rnd.make_losses(networks))(state.predictor_params, state.target_params, obs)
    difference = networks.net.apply(state.predictor_params, obs) - networks.net.apply(state.target_params, obs)
    np.testing.assert_allclose(error, np.mean(np.square(difference), axis=1), rtol=1e-5)
    np.testing.assert_allclose(loss, np.mean(np.square(difference)), rtol=1e-5)


def test_error_falls_on_trained_states_and_stays_higher_on_unseen():
    config = dataclasses.replace(CONFIG, rnd=dataclasses.replace(CONFIG.rnd, learning_rate=1e-3))
    networks = rnd.make_networks(config)
    state = rnd.init(networks, config, jax.random.key(0))
    error_fn = jax.jit(rnd.make_error(networks))
    seen, unseen = (
        observations(jax.random.key(1), 256, (-0.5, 0.5)),
        observations(jax.random.key(2), 256, (2.5, 3.5)),
    )
    before = float(jnp.mean(error_fn(state.predictor_params, state.target_params, seen)))
    update = jax.jit(rnd.make_update(networks, config))
    for key in jax.random.split(jax.random.key(3), 300):
        batch = {k: v[jax.random.randint(key, (32,), 0, 256)] for k, v in seen.items()}
        state, _, metrics = update(state, batch)
    after_seen = float(jnp.mean(error_fn(state.predictor_params, state.target_params, seen)))
    after_unseen = float(jnp.mean(error_fn(state.predictor_params, state.target_params, unseen)))
    assert not bool(metrics["rnd/nonfinite"])
    assert after_seen < 0.3 * before, (before, after_seen)
    assert after_unseen > 2.0 * after_seen, (after_seen, after_unseen)


def test_intrinsic_reward_modes():
    error = jnp.array([1.0, 3.0, 2000.0])
    for mode, clipped in (("paper", 2000.0), ("authors", 1000.0)):
        config = dataclasses.replace(CONFIG, rnd=dataclasses.replace(CONFIG.rnd, normalization=mode))
        reward, stats = rnd.intrinsic_reward(init_running_scale(), error, config)
        np.testing.assert_allclose(reward, [1.0, 3.0, clipped])
        assert float(stats.scale) > 1.0
