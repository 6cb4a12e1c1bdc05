"""SAC: hand-computed losses (jitted and not), the temperature's gradient sign, parameter
isolation, non-finite flags, and learning a point-mass task reproducibly."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import point_mass
from r3l_jax import sac
from r3l_jax.config import Config, state_obs_spec, tiny
from r3l_jax.networks import Critic

CONFIG = tiny(Config(obs=state_obs_spec(3), action_dim=2))
JIT_OR_NOT = pytest.mark.parametrize("transform", [lambda f: f, jax.jit], ids=["eager", "jit"])


def batch_of(key, n=8):
    k1, k2, k3 = jax.random.split(key, 3)
    return {
        "obs": {"state": jax.random.normal(k1, (n, 3))},
        "action": jax.random.uniform(k2, (n, 2), minval=-1, maxval=1),
        "next_obs": {"state": jax.random.normal(k3, (n, 3))},
    }


@pytest.fixture(scope="module")
def setup():
    networks = sac.make_networks(CONFIG)
    state = sac.init(networks, CONFIG, jax.random.key(0))
    return networks, state


def test_tanh_gaussian_log_prob_matches_change_of_variables():
    mean, log_std, u = np.array([0.3, -1.0]), np.array([-0.5, 0.2]), np.array([0.7, -2.5])
    std = np.exp(log_std)
    normal = -0.5 * ((u - mean) / std) ** 2 - np.log(std * np.sqrt(2 * np.pi))
    expected = np.sum(normal - np.log(1 - np.tanh(u) ** 2))
    got = sac.tanh_gaussian_log_prob(jnp.array(mean), jnp.array(log_std), jnp.array(u))
    np.testing.assert_allclose(got, expected, rtol=1e-5)


def test_soft_q_target_by_hand():
    # r + gamma (min(Q1, Q2) - alpha log pi) = 1 + 0.9 (min(2, 3) - 0.5 * -1) = 3.25
    got = sac.soft_q_target(jnp.array([1.0]), 0.9, jnp.array([[2.0], [3.0]]), 0.5, jnp.array([-1.0]))
    np.testing.assert_allclose(got, [3.25])


@JIT_OR_NOT
def test_critic_and_actor_losses_match_hand_computation(setup, transform):
    networks, state = setup
    losses = sac.make_losses(networks, CONFIG)
    batch, reward, key, alpha = batch_of(jax.random.key(1)), jnp.arange(8.0), jax.random.key(2), 0.7
    loss, (features, _, _) = transform(losses.critic)(
        state.critic_params, state.target_critic_params, state.actor_params, alpha, batch, reward, key
    )
    # Recompute with plain array maths from the networks' raw outputs.
    mean, log_std = networks.actor.apply(state.actor_params, batch["next_obs"]["state"])
    u = mean + np.exp(log_std) * jax.random.normal(key, mean.shape)
    log_pi = sac.tanh_gaussian_log_prob(mean, log_std, u)
    next_q = networks.critic.apply(state.target_critic_params, batch["next_obs"], np.tanh(u))
    target = reward + 0.99 * (np.min(next_q, axis=0) - alpha * log_pi)
    q = networks.critic.apply(state.critic_params, batch["obs"], batch["action"])
    np.testing.assert_allclose(loss, 0.5 * np.sum(np.mean((q - target) ** 2, axis=1)), rtol=1e-5)
    np.testing.assert_allclose(features, batch["obs"]["state"], rtol=1e-6)  # state obs: identity encoder

    actor_loss, log_prob = transform(losses.actor)(state.actor_params, state.critic_params, alpha, features, key)
    mean, log_std = networks.actor.apply(state.actor_params, features)
    u = mean + np.exp(log_std) * jax.random.normal(key, mean.shape)
    q = networks.critic.apply(state.critic_params, features, np.tanh(u), method=Critic.q_from_features)
    expected = np.mean(alpha * sac.tanh_gaussian_log_prob(mean, log_std, u) - np.min(q, axis=0))
    np.testing.assert_allclose(actor_loss, expected, rtol=1e-5)


def alpha_step(networks, log_alpha, log_prob):
    losses = sac.make_losses(networks, CONFIG)
    return jax.grad(lambda la: losses.alpha(la, jnp.full((8,), log_prob))[0])(log_alpha)


def test_alpha_rises_when_entropy_below_target(setup):
    networks, state = setup
    # target entropy -2; log pi = 5 means entropy -5 < -2: too deterministic, so alpha must rise.
    grad = alpha_step(networks, state.log_alpha, 5.0)
    assert grad < 0  # descent on log_alpha increases it
    np.testing.assert_allclose(grad, -(5.0 - 2.0) * np.exp(state.log_alpha), rtol=1e-6)
    # log pi = -5: entropy 5 > -2, so alpha must fall.
    assert alpha_step(networks, state.log_alpha, -5.0) > 0


def test_update_moves_each_parameter_set_and_flags_nonfinite(setup):
    networks, state = setup
    update = jax.jit(sac.make_update(networks, CONFIG))
    batch = batch_of(jax.random.key(5))
    new_state, metrics = update(state, batch, jnp.ones(8), jax.random.key(6))
    changed = jax.tree.map(lambda a, b: bool(jnp.any(a != b)), state, new_state)
    assert all(jax.tree.leaves(changed.actor_params)) and all(jax.tree.leaves(changed.critic_params))
    assert not bool(metrics["sac/nonfinite"])
    bad = dict(batch, action=batch["action"].at[0, 0].set(jnp.nan))
    assert bool(update(state, bad, jnp.ones(8), jax.random.key(6))[1]["sac/nonfinite"])


def test_critic_loss_does_not_reach_actor(setup):
    networks, state = setup
    losses = sac.make_losses(networks, CONFIG)
    grads = jax.grad(
        lambda a: losses.critic(
            state.critic_params,
            state.target_critic_params,
            a,
            1.0,
            batch_of(jax.random.key(7)),
            jnp.zeros(8),
            jax.random.key(8),
        )[0]
    )(state.actor_params)
    # The target depends on the actor only through stop_gradient.
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads))


def test_twin_critics_are_one_vmapped_ensemble(setup):
    networks, state = setup
    kernels = [x for x in jax.tree.leaves(state.critic_params) if x.ndim == 3]
    assert kernels and all(k.shape[0] == 2 for k in kernels)
    assert not np.allclose(kernels[0][0], kernels[0][1])  # independently initialised heads


def test_critic_layer_norm_normalises_each_hidden_layer_of_every_q_head():
    config = dataclasses.replace(CONFIG, sac=dataclasses.replace(CONFIG.sac, critic_layer_norm=True))
    networks = sac.make_networks(config)
    state = sac.init(networks, config, jax.random.key(0))
    heads = state.critic_params["params"]["heads"]["VmapMLP_0"]
    assert sorted(k for k in heads if k.startswith("LayerNorm")) == ["LayerNorm_0", "LayerNorm_1"]
    assert heads["LayerNorm_0"]["scale"].shape == (2, config.sac.hidden[0])  # one per twin
    # At init the biases are zero, so LayerNorm makes Q blind to the scale of its input.
    features, action = jax.random.normal(jax.random.key(1), (8, 3)), jax.random.normal(jax.random.key(4), (8, 2))
    q = networks.critic.apply(state.critic_params, features, action, method=Critic.q_from_features)
    q_scaled = networks.critic.apply(state.critic_params, 1e3 * features, 1e3 * action, method=Critic.q_from_features)
    np.testing.assert_allclose(q, q_scaled, rtol=1e-3, atol=1e-4)
    batch = batch_of(jax.random.key(2))
    new_state, metrics = jax.jit(sac.make_update(networks, config))(state, batch, jnp.ones(8), jax.random.key(3))
    assert np.isfinite(float(metrics["sac/critic_loss"])) and not bool(metrics["sac/nonfinite"])
    assert not np.allclose(new_state.critic_params["params"]["heads"]["VmapMLP_0"]["LayerNorm_0"]["scale"], 1.0)


def test_point_mass_learns_and_reproduces():
    """SAC (hidden (64, 64), batch 128) on the point mass: 100 episodes x 16 envs, 2,000 updates.

    Uniform actions end ~0.75 from the target; the trained deterministic policy must end < 0.15.
    """
    train = point_mass.make_train(point_mass.point_mass_config())
    curve = train(jax.random.key(0), 100)
    distance = np.asarray(curve["eval/final_distance"])
    assert distance[-5:].mean() < 0.15, distance[::10]
    again = train(jax.random.key(0), 100)
    np.testing.assert_array_equal(distance, np.asarray(again["eval/final_distance"]))
