"""What defines a task: its scene, how its object state maps to qpos, its measures and its starts."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs.render import Camera
from envs.scene import SceneSpec


def no_diagnostics(metrics: dict[str, jax.Array]) -> dict[str, jax.Array]:
    return {}


@dataclasses.dataclass(frozen=True)
class Task:
    """A D'Claw task, as pure functions of its low-dimensional object state.

    The object state is what an evaluation start or a goal names: the valve angle, the four bead
    offsets, or the free object's (x, y, yaw). `measures_toward(object_qpos, goal)` returns the
    true reward, the evaluation measure and success toward any goal object state, and the object
    pose; `measures(object_qpos)` is that at the task's goal, and goes to `metrics`, never into a
    pixel policy's observation. `reset_goals` are the reset-controller baseline's reset states, one
    per row (paper, App. C; facts section 4.8). `diagnostics(metrics)` reads one env's `metrics` and
    returns scalars a training run logs per policy to show where the object is (none by default).
    """

    name: str
    scene: SceneSpec
    camera: Camera  # the authors' free camera for the task
    goal: np.ndarray
    reset_goals: np.ndarray
    initial_object_state: np.ndarray
    eval_starts: np.ndarray
    object_qpos: Callable[[jax.Array], jax.Array]
    measures_toward: Callable[[jax.Array, jax.Array], dict[str, jax.Array]]
    state_features: Callable[[jax.Array], jax.Array]
    sample_start: Callable[[jax.Array], jax.Array]
    diagnostics: Callable[[dict[str, jax.Array]], dict[str, jax.Array]] = no_diagnostics

    @property
    def object_state_size(self) -> int:
        return self.goal.shape[0]

    def measures(self, object_qpos: jax.Array) -> dict[str, jax.Array]:
        return self.measures_toward(object_qpos, self.goal)


def angle_distance(a: jax.Array, b: jax.Array) -> jax.Array:
    """|a - b| wrapped into [0, pi]."""
    return jnp.abs(jnp.arctan2(jnp.sin(a - b), jnp.cos(a - b)))
