"""The simulated D'Claw and R3L's three tasks as pure, reset-free JAX environments.

env = envs.load("valve")                  # or "beads", "free_object"
state = env.reset(jax.random.key(0))
state = jax.jit(env.step)(state, action)  # vmap for batches; step never resets
"""

from __future__ import annotations

import dataclasses

# `_mjx` first: every later import of MJX finds it imported, without its warp notice.
from envs import _mjx, beads, free_object, valve  # noqa: F401
from envs.env import Env, EnvConfig, State
from envs.task import Task

TASKS: dict[str, Task] = {task.name: task for task in (valve.TASK, beads.TASK, free_object.TASK)}


def load(name: str, **overrides) -> Env:
    """The task `name` with `EnvConfig` fields overridden, e.g. load("valve", physics="c")."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}")
    fields = {f.name for f in dataclasses.fields(EnvConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown override(s) {', '.join(unknown)} for {name!r}; valid: {', '.join(sorted(fields))}")
    return Env(TASKS[name], EnvConfig(**overrides))


__all__ = ["Env", "EnvConfig", "State", "TASKS", "Task", "load"]
