"""The train state: R3L's learners by default, methods as data, vmap over seeds, overflow-safe
counters, and save/restore giving identical actions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from r3l_jax import counters, sac
from r3l_jax import train_state as ts
from r3l_jax.config import Config, pixel_obs_spec, tiny
from r3l_jax.networks import example_observation
from r3l_jax.replay import make_replay

CONFIG = tiny(Config(obs=pixel_obs_spec(16)))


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
    assert state.perturb.vice is None and state.perturb.rnd is not None and state.vae is None
    vice_only = ts.make_train_state(
        networks,
        CONFIG,
        replay,
        jax.random.key(0),
        forward=ts.PolicyLearners(vice=True, rnd=False),
        perturb=None,
    )
    assert vice_only.perturb is None and vice_only.forward.rnd is None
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
    sac_state, _ = ts.make_updates(networks, CONFIG).sac(
        state.forward.sac, batch, jnp.ones(4), jax.random.key(2)
    )
    state = state.replace(
        forward=state.forward.replace(sac=sac_state), env_steps=counters.add(state.env_steps, 7)
    )
    ts.save(str(tmp_path / "checkpoint"), state)
    restored = ts.restore(str(tmp_path / "checkpoint"), make(jax.random.key(9)))
    act = jax.jit(
        lambda s, deterministic: sac.act(networks.sac, s, obs, jax.random.key(3), deterministic),
        static_argnums=1,
    )
    for deterministic in (True, False):
        np.testing.assert_array_equal(
            act(state.forward.sac, deterministic), act(restored.forward.sac, deterministic)
        )
    assert counters.to_int(restored.env_steps) == 7
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), state, restored))
