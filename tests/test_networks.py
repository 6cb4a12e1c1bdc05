"""Networks: pixel rescaling, output shapes for pixel, latent and state observations, and one
clear trace-time error when the data disagree with the config."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from r3l_jax import sac
from r3l_jax.config import Config, latent_obs_spec, pixel_obs_spec, state_obs_spec, tiny
from r3l_jax.networks import example_observation, pixels_to_signed_unit


def test_pixels_rescaled_to_signed_unit():
    np.testing.assert_allclose(pixels_to_signed_unit(jnp.array([0, 255], jnp.uint8)), [-1.0, 1.0])


@pytest.mark.parametrize(
    "spec", [pixel_obs_spec(16), latent_obs_spec(4), state_obs_spec(5)], ids=["pixels", "latent", "state"]
)
def test_actor_and_critic_shapes(spec):
    config = tiny(Config(obs=spec, action_dim=3))
    networks = sac.make_networks(config)
    state = sac.init(networks, config, jax.random.key(0))
    obs = example_observation(spec, (2, 4))  # any leading batch axes
    action = sac.act(networks, state, obs, jax.random.key(1))
    assert action.shape == (2, 4, 3) and bool(jnp.all(jnp.abs(action) <= 1))
    q = networks.critic.apply(state.critic_params, obs, action)
    assert q.shape == (2, 2, 4)  # [num_critics, *batch]


def test_observation_mismatch_is_one_clear_trace_time_error():
    config = tiny(Config(obs=pixel_obs_spec(16)))
    networks = sac.make_networks(config)
    state = sac.init(networks, config, jax.random.key(0))
    obs = example_observation(pixel_obs_spec(32), (2,))
    del obs["last_action"]
    with pytest.raises(ValueError, match="observation does not match") as error:
        jax.jit(lambda s, o: sac.act(networks, s, o, jax.random.key(0)))(state, obs)
    assert "missing key 'last_action'" in str(error.value) and "'pixels' has shape (2, 32, 32, 3)" in str(error.value)
