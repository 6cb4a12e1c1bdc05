"""The gymnasium door: gymnasium's own `check_env`, the observations and actions of the JAX env,
and resets only where asked."""

import gymnasium
import jax
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs import dclaw, gym


@pytest.fixture(scope="module")
def env():
    return gymnasium.make("r3l_jax/valve-v0", image_size=16, episode_steps=2, render_mode="rgb_array").unwrapped


def test_gymnasium_checks_the_env(env):
    check_env(env)  # through its registered spec, the render mode and close() too
    assert isinstance(env, gym.DClawEnv) and env.render().shape == (16, 16, 3)


def test_observations_match_the_jax_env_and_metrics_are_in_info(env):
    obs, info = env.reset(seed=3)
    like = jax.eval_shape(env.env.reset, jax.random.key(0))
    assert {k: (v.shape, v.dtype) for k, v in obs.items()} == {k: (v.shape, v.dtype) for k, v in like.obs.items()}
    assert set(info) == set(like.metrics) | {"steps"}
    np.testing.assert_array_equal(obs["claw_qpos"], dclaw.RESET_POSE)  # the training start
    assert obs in env.observation_space


def test_no_reset_unless_asked(env):
    env.reset(seed=0)
    action = np.full(9, 0.5, np.float32)
    _, _, terminated, truncated, _ = env.step(action)
    assert not terminated and not truncated
    moved, _, _, truncated, info = env.step(action)
    assert truncated and info["steps"] == 2  # episode_steps=2
    kept, info = env.reset()  # the claw stays where it is; only the step count starts again
    np.testing.assert_array_equal(kept["claw_qpos"], moved["claw_qpos"])
    assert info["steps"] == 0
    start, _ = env.reset(seed=0)
    assert not np.array_equal(start["claw_qpos"], moved["claw_qpos"])
    _, info = env.reset(options={"eval_start": 5})
    np.testing.assert_allclose(info["object_angle"], envs.TASKS["valve"].eval_starts[5, 0])
    with pytest.raises(ValueError, match="eval_start must be in"):
        env.reset(options={"eval_start": 8})
