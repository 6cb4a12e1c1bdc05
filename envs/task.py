"""What defines a task: its scene, how its object state maps to qpos, its measures and its starts."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs.render import Camera
from envs.scene import SceneSpec


@dataclasses.dataclass(frozen=True)
class Task:
    """A D'Claw task, as pure functions of its low-dimensional object state.

    The object state is what an evaluation start or a goal names: the valve angle, the four bead
    offsets, or the free object's (x, y, yaw). `measures(object_qpos)` returns the true reward,
    the evaluation measure, success and the object pose, all of which go to `metrics` and never
    into a pixel policy's observation.
    """

    name: str
    scene: SceneSpec
    camera: Camera  # the authors' free camera for the task
    goal: np.ndarray
    initial_object_state: np.ndarray
    eval_starts: np.ndarray
    object_qpos: Callable[[jax.Array], jax.Array]
    measures: Callable[[jax.Array], dict[str, jax.Array]]
    state_features: Callable[[jax.Array], jax.Array]
    sample_start: Callable[[jax.Array], jax.Array]
    horizon: int

    @property
    def object_state_size(self) -> int:
        return self.goal.shape[0]


def angle_distance(a: jax.Array, b: jax.Array) -> jax.Array:
    """|a - b| wrapped into [0, pi]."""
    return jnp.abs(jnp.arctan2(jnp.sin(a - b), jnp.cos(a - b)))
