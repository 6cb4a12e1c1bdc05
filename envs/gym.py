"""A gymnasium door to the project's JAX envs, for code that drives an env from a host loop
(Stable-Baselines3, your own): `pip install -e '.[gym]'`.

    from envs import gym
    env = gym.make("valve")                        # any `envs.load` override too: image_size=16, physics="c"
    env = gymnasium.make("r3l_jax/valve-v0")       # the same, registered ("beads", "free_object" too)
    obs, info = env.reset(seed=0)                  # the training start
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Observations are those of `envs.load(task)`: a Dict of `pixels` (uint8 HxWx3; absent with
`image_size=None`), `claw_qpos` (9) and `last_action` (9). Actions are the 9 normalized joint commands
in [-1, 1]. `info` holds the state's metrics (true reward, evaluation measure, success, object pose,
state_obs, ...) and `steps`, the control steps since the last reset. The reward is the task's true
reward, the one the oracle methods (`sac_true`) learn from; R3L learns its own from goal examples.

Reset-free, as the envs are: `terminated` is always False, and `truncated` too unless
`episode_steps` is given, when it is True once `episode_steps` steps have passed since the last
reset. What `reset` does:
* `reset(seed=s)`, and the first `reset()`: the training start (`env.reset`), with a JAX key from
  the seed.
* a later `reset()`: nothing moves; the claw and the object stay where they are and only the
  episode's step count starts again, so an agent that resets after every truncation still learns
  reset-free.
* `reset(options={"eval_start": i})`: the task's evaluation start i (`env.reset_to`).
"""

from __future__ import annotations

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces

import envs
from envs.env import Env, State

# JAX keys come from seeds below this, drawn from gymnasium's generator.
_MAX_SEED = 2**31


def observation_space(env: Env) -> spaces.Dict:
    """The env's observations as gymnasium spaces. Every claw joint's range lies well within
    [-pi, pi], which holds its angle even where contacts push it a little past its limit."""
    members = {
        "claw_qpos": spaces.Box(-np.pi, np.pi, (env.action_size,), np.float32),
        "last_action": spaces.Box(-1.0, 1.0, (env.action_size,), np.float32),
    }
    size = env.config.image_size
    if size is not None:
        members["pixels"] = spaces.Box(0, 255, (size, size, 3), np.uint8)
    return spaces.Dict(members)


def to_numpy(tree: dict) -> dict:
    """Fresh numpy copies of a state's arrays: gymnasium's callers keep what they are given, so
    no two calls may share one."""
    return {name: np.array(value) for name, value in jax.device_get(tree).items()}


class DClawEnv(gymnasium.Env):
    """`envs.load(task)` as a `gymnasium.Env` (module docstring); `make` builds one."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}  # one control step is 0.1 s

    def __init__(self, env: Env, episode_steps: int | None = None, render_mode: str | None = None):
        if episode_steps is not None and episode_steps < 1:
            raise ValueError(f"episode_steps must be >= 1 or None, got {episode_steps}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if render_mode is not None and env.config.image_size is None:
            raise ValueError("render_mode='rgb_array' shows the env's pixels: load it with an image_size")
        self.env, self.episode_steps, self.render_mode = env, episode_steps, render_mode
        self.observation_space = observation_space(env)
        self.action_space = spaces.Box(-1.0, 1.0, (env.action_size,), np.float32)
        self._step = jax.jit(env.step)  # compiled once: every call has the same shapes
        self._reset_to = jax.jit(env.reset_to)
        self._state: State | None = None
        self._episode_step = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        options = options or {}
        unknown = sorted(set(options) - {"eval_start"})
        if unknown:
            raise ValueError(f"unknown reset option(s) {', '.join(unknown)}; the one option is eval_start")
        if "eval_start" in options:
            self._state = self._reset_to(self._key(), self._eval_start(options["eval_start"]))
        elif seed is not None or self._state is None:
            self._state = self._reset_to(self._key(), jnp.asarray(self.env.task.initial_object_state))
        self._episode_step = 0
        return self._observation(), self._info()

    def step(self, action) -> tuple[dict, float, bool, bool, dict]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        self._state = self._step(self._state, jnp.asarray(action, jnp.float32))
        self._episode_step += 1
        truncated = self.episode_steps is not None and self._episode_step >= self.episode_steps
        return self._observation(), float(self._state.reward), False, truncated, self._info()

    def render(self) -> np.ndarray | None:
        if self.render_mode is None or self._state is None:
            return None
        return np.array(self._state.obs["pixels"])

    def _key(self) -> jax.Array:
        """A JAX key drawn from gymnasium's seeded generator, so `reset(seed=s)` repeats itself."""
        return jax.random.key(int(self.np_random.integers(_MAX_SEED)))

    def _eval_start(self, index: int) -> jax.Array:
        starts = self.env.eval_starts
        if not 0 <= index < len(starts):
            raise ValueError(f"eval_start must be in [0, {len(starts) - 1}] for {self.env.name}, got {index}")
        return jnp.asarray(starts[index])

    def _observation(self) -> dict:
        return to_numpy(self._state.obs)

    def _info(self) -> dict:
        return to_numpy(self._state.metrics) | {"steps": self._episode_step}


def make(task: str, episode_steps: int | None = None, render_mode: str | None = None, **overrides) -> DClawEnv:
    """The task as a `gymnasium.Env`; `overrides` are `envs.load`'s (image_size, physics, contacts, ...)."""
    return DClawEnv(envs.load(task, **overrides), episode_steps, render_mode)


for _task in envs.TASKS:
    gymnasium.register(f"r3l_jax/{_task}-v0", entry_point=make, kwargs={"task": _task})
