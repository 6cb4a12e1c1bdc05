"""The train state: R3L's learners by default, methods as data, vmap over seeds, overflow-safe
counters, and save/restore giving identical actions."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from r3l_jax import checkpoint, counters, methods, rnd, sac, vae, vice
from r3l_jax import train_state as ts
from r3l_jax.config import Config, latent_obs_spec, pixel_obs_spec, tiny
from r3l_jax.networks import example_observation
from r3l_jax.policies import PolicySpec, policy_specs
from r3l_jax.replay import make_replay
from r3l_jax.running_stats import RunningMean, RunningScale

CONFIG = tiny(Config(obs=pixel_obs_spec(16)))


def task_policy(extrinsic: float, rnd: float) -> PolicySpec:
    """R3L's task policy (its own classifier and RND pair) with the weights c_ext and c_RND."""
    return policy_specs(methods.get("r3l"), (extrinsic, 1.0), (rnd, 1.0))[0]


@pytest.fixture(scope="module")
def built():
    networks = ts.make_networks(CONFIG)
    one_step = jax.tree.map(lambda x: x[0], example_observation(CONFIG.obs))
    replay = make_replay(one_step, {"action": jnp.zeros(9)}, capacity=40, segment_length=5, num_envs=2)
    return networks, replay, jax.jit(lambda key: ts.make_train_state(networks, CONFIG, replay, key))


def test_r3l_default_and_methods_as_data(built):
    networks, replay, make = built
    state = make(jax.random.key(0))
    assert state.forward.vice is not None and state.forward.rnd is not None
    assert state.second.vice is None and state.second.rnd is not None and state.vae is None
    vice_only = ts.make_train_state(
        networks,
        CONFIG,
        replay,
        jax.random.key(0),
        policies=policy_specs(methods.get("vice"), (1.0, 1.0), (1.0, 1.0)),
    )
    assert vice_only.second is None and vice_only.forward.rnd is None
    with pytest.raises(ValueError, match="without it"):
        ts.make_train_state(ts.make_networks(CONFIG, with_rnd=False), CONFIG, replay, jax.random.key(0))


def test_vmapped_over_seeds(built):
    _, _, make = built
    states = jax.vmap(make)(jax.random.split(jax.random.key(0), 3))
    assert states.forward.replay.observations["pixels"].shape == (3, 4, 6, 2, 16, 16, 3)
    kernels = jax.tree.leaves(states.forward.sac.actor_params)[-1]
    assert not np.allclose(kernels[0], kernels[1])  # different seeds, different parameters


def test_counter_carries_into_the_high_word():
    counter = counters.add(counters.UInt64(jnp.uint32(0), jnp.uint32(2**32 - 3)), 5)
    assert counters.to_int(counter) == 2**32 + 2
    assert counters.to_int(jax.jit(counters.add)(counter, 7)) == 2**32 + 9


def test_save_restore_gives_identical_actions(built, tmp_path):
    networks, _, make = built
    state = make(jax.random.key(0))
    obs = example_observation(CONFIG.obs, (4,))
    obs["pixels"] = jax.random.randint(jax.random.key(1), obs["pixels"].shape, 0, 256).astype(jnp.uint8)
    # Move the parameters away from their initial values first, so restore cannot hide behind init.
    batch = {"obs": obs, "action": jnp.zeros((4, 9)), "next_obs": obs}
    sac_update = jax.jit(ts.make_updates(networks, CONFIG).sac)
    sac_state, _ = sac_update(state.forward.sac, batch, jnp.ones(4), jax.random.key(2))
    state = state.replace(forward=state.forward.replace(sac=sac_state), env_steps=counters.add(state.env_steps, 7))
    checkpoint.save(tmp_path, 7, state, {})
    restored, _ = checkpoint.restore(tmp_path, make(jax.random.key(9)), {})
    act = jax.jit(
        lambda s, deterministic: sac.act(networks.sac, s, obs, jax.random.key(3), deterministic),
        static_argnums=1,
    )
    for deterministic in (True, False):
        np.testing.assert_array_equal(act(state.forward.sac, deterministic), act(restored.forward.sac, deterministic))
    assert counters.to_int(restored.env_steps) == 7
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), state, restored))


def test_policy_update_composes_vice_rnd_and_sac_on_frozen_latents():
    """R3L's forward update: VICE logit + RND bonus as reward, SAC on the frozen VAE's latents,
    stored in the replay at collection as the iteration stores them."""
    latent_dim = CONFIG.vae.latent_dim
    config = dataclasses.replace(CONFIG, sac=dataclasses.replace(CONFIG.sac, obs=latent_obs_spec(latent_dim)))
    networks = ts.make_networks(config, with_vae=True)
    one_step = jax.tree.map(lambda x: x[0], example_observation(config.obs)) | {"latent": jnp.zeros(latent_dim)}
    replay = make_replay(one_step, {"action": jnp.zeros(9)}, capacity=10, segment_length=5, num_envs=2)
    vae_state = vae.init(networks.vae, jax.random.key(1))
    state = ts.make_train_state(networks, config, replay, jax.random.key(0), vae_state=vae_state)
    forward = with_one_turn(state.forward, replay, lambda pixels: vae.encode(networks.vae, vae_state.params, pixels))
    update = jax.jit(ts.make_policy_update(networks, config, replay, task_policy(1.0, 1.0)))
    new_forward, metrics = update(forward, jax.random.key(3))
    for name in ("reward/extrinsic", "reward/rnd", "rnd/loss", "sac/critic_loss", "replay/nonfinite"):
        assert name in metrics and bool(jnp.isfinite(metrics[name]))
    assert new_forward.rnd_reward_scale.scale != forward.rnd_reward_scale.scale
    assert new_forward.extrinsic_reward_scale.scale != forward.extrinsic_reward_scale.scale
    assert not jax.tree.all(jax.tree.map(jnp.array_equal, forward.sac.actor_params, new_forward.sac.actor_params))
    np.testing.assert_array_equal(
        new_forward.vice.params["params"]["MLP_0"]["Dense_0"]["kernel"],
        forward.vice.params["params"]["MLP_0"]["Dense_0"]["kernel"],
    )


def with_one_turn(policy: ts.PolicyState, replay, encode=None) -> ts.PolicyState:
    """`policy` with one turn of 5 steps of random pixels, in each of 2 envs, in its replay; with
    `encode`, their latents too."""
    pixels = jax.random.randint(jax.random.key(2), (6, 2, 16, 16, 3), 0, 256).astype(jnp.uint8)
    observations = {"pixels": pixels, "claw_qpos": jnp.ones((6, 2, 9)), "last_action": jnp.zeros((6, 2, 9))}
    if encode is not None:
        observations["latent"] = encode(pixels)
    return policy.replace(replay=replay.add(policy.replay, observations, {"action": jnp.zeros((5, 2, 9))}))


def test_reward_composition_matches_a_hand_computation(built):
    """r = c_ext * logit / s_ext + c_rnd * e(s) / s_RND on the batch's s_t, with the scales from before."""
    networks, replay, make = built
    state = make(jax.random.key(0))
    forward = with_one_turn(state.forward, replay).replace(
        extrinsic_reward_scale=RunningScale(jnp.float32(2.0)), rnd_reward_scale=RunningScale(jnp.float32(4.0))
    )
    spec = task_policy(0.5, 3.0)
    key = jax.random.key(3)
    _, metrics = jax.jit(ts.make_policy_update(networks, CONFIG, replay, spec))(forward, key)

    batch = replay.sample(forward.replay, jax.random.split(key)[0], CONFIG.sac.batch_size)
    logits = vice.make_reward(networks.vice, CONFIG)(forward.vice.params, batch["obs"])
    error = rnd.make_error(networks.rnd)(forward.rnd.predictor_params, forward.rnd.target_params, batch["obs"])
    np.testing.assert_allclose(metrics["reward/extrinsic"], np.mean(logits / 2.0), rtol=1e-5)
    np.testing.assert_allclose(metrics["reward/rnd"], np.mean(error / 4.0), rtol=1e-5)
    np.testing.assert_allclose(metrics["reward/total"], np.mean(0.5 * logits / 2.0 + 3.0 * error / 4.0), rtol=1e-5)


def test_n_step_return_sums_the_turns_rewards_scored_as_step_t(built):
    """With n_step = 3: r_t + gamma r_t+1 + gamma^2 r_t+2 while the turn lasts, each r scored by the
    classifier and the predictor before the step, over the scales from before the batch."""
    networks, replay, make = built
    config = dataclasses.replace(CONFIG, sac=dataclasses.replace(CONFIG.sac, n_step=3))
    state = make(jax.random.key(0))
    forward = with_one_turn(state.forward, replay).replace(
        extrinsic_reward_scale=RunningScale(jnp.float32(2.0)), rnd_reward_scale=RunningScale(jnp.float32(4.0))
    )
    spec = task_policy(0.5, 3.0)
    key = jax.random.key(3)
    _, metrics = jax.jit(ts.make_policy_update(networks, config, replay, spec))(forward, key)

    batch = replay.sample(forward.replay, jax.random.split(key)[0], CONFIG.sac.batch_size, n_step=3)
    logit = functools.partial(vice.make_reward(networks.vice, CONFIG), forward.vice.params)
    error = functools.partial(rnd.make_error(networks.rnd), forward.rnd.predictor_params, forward.rnd.target_params)

    def reward(obs):
        return 0.5 * logit(obs) / 2.0 + 3.0 * error(obs) / 4.0

    later = [jax.tree.map(lambda x, i=i: x[i], batch["later"]["obs"]) for i in range(2)]
    valid = np.asarray(batch["later"]["valid"])
    gamma = CONFIG.sac.discount
    expected = reward(batch["obs"]) + sum(gamma ** (i + 1) * valid[i] * reward(later[i]) for i in range(2))
    np.testing.assert_allclose(metrics["reward/total"], np.mean(expected), rtol=1e-5)
    assert valid.any() and not valid.all()  # the turn's end cut some returns


def test_extrinsic_centering_subtracts_the_running_mean_from_before_the_batch(built):
    networks, replay, _ = built
    config = dataclasses.replace(CONFIG, extrinsic_reward_centering=True)
    state = jax.jit(lambda key: ts.make_train_state(networks, config, replay, key))(jax.random.key(0))
    forward = with_one_turn(state.forward, replay).replace(
        extrinsic_reward_scale=RunningScale(jnp.float32(2.0)), extrinsic_reward_mean=RunningMean(jnp.float32(3.0))
    )
    key = jax.random.key(3)
    update = ts.make_policy_update(networks, config, replay, task_policy(1.0, 0.0))
    new_forward, metrics = jax.jit(update)(forward, key)

    batch = replay.sample(forward.replay, jax.random.split(key)[0], CONFIG.sac.batch_size)
    logits = vice.make_reward(networks.vice, CONFIG)(forward.vice.params, batch["obs"])
    np.testing.assert_allclose(metrics["reward/extrinsic"], np.mean((logits - 3.0) / 2.0), rtol=1e-5)
    np.testing.assert_allclose(new_forward.extrinsic_reward_mean.mean, 0.99 * 3.0 + 0.01 * np.mean(logits), rtol=1e-5)
    # The std of the centred reward is the std of the raw one: the scale moves as without centring.
    np.testing.assert_allclose(
        new_forward.extrinsic_reward_scale.scale, 0.99 * 2.0 + 0.01 * max(np.std(logits), 1e-3), rtol=1e-5
    )
    assert ts.make_train_state(networks, CONFIG, replay, key).forward.extrinsic_reward_mean is None
