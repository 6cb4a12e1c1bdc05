"""Episodic resets, for the with-resets ablation and for evaluation.

The environments themselves never reset. `Episodic` resets every `period` control steps to a draw
from the task's start distribution (valve: uniform angle; beads: uniform valid offsets; free
object: x, y in +-8 cm, uniform yaw), using the rng stream carried in the state's info.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.env import Env, State


class Episodic:
    """`env` with a reset every `period` steps. `info["episode_done"]` marks the step that ended an
    episode; its `obs` is already the next episode's first, and `info["final_obs"]` holds the
    observation the episode ended in (for bootstrapping), while `metrics` describe that final
    state too."""

    def __init__(self, env: Env, period: int):
        if period < 1:
            raise ValueError(f"the reset period must be >= 1 control step, got {period}")
        self.env, self.period = env, period
        self.action_size = env.action_size
        self.eval_starts = env.eval_starts

    def reset(self, key: jax.Array) -> State:
        key_start, key_state = jax.random.split(key)
        return self._with_episode_info(self.env.reset_to(key_state, self.env.task.sample_start(key_start)))

    def reset_to(self, key: jax.Array, object_state: jax.Array) -> State:
        return self._with_episode_info(self.env.reset_to(key, object_state))

    def step(self, state: State, action: jax.Array) -> State:
        stepped = self.env.step(state, action)
        done = stepped.info["steps"] % self.period == 0
        key_next, key_start, key_state = jax.random.split(state.info["rng"], 3)
        fresh = self.env.reset_to(key_state, self.env.task.sample_start(key_start))
        physics, obs = jax.tree.map(
            lambda new, old: jnp.where(done, new, old), (fresh.physics, fresh.obs), (stepped.physics, stepped.obs)
        )
        info = {**stepped.info, "rng": key_next, "episode_done": done, "final_obs": stepped.obs}
        return stepped.replace(physics=physics, obs=obs, info=info)

    def _with_episode_info(self, state: State) -> State:
        return state.replace(info={**state.info, "episode_done": jnp.zeros((), bool), "final_obs": state.obs})
