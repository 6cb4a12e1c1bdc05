"""Valve rotation: turn a three-pronged valve on a free hinge to -pi/2 from any angle."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from envs.scene import SceneSpec, claw_object_pairs, prong_names, three_prongs
from envs.task import Camera, Task, angle_distance

GOAL_ANGLE = -math.pi / 2
SUCCESS_ANGLE = math.radians(15)
PRONGS = prong_names("valve")


WORLD = f"""
    <geom name="floor" type="plane" size="0.4 0.4 0.01" rgba="0.55 0.5 0.45 1"/>
    <geom name="valve_stand" type="box" size="0.03 0.03 0.024" pos="0 0 0.024" rgba="0.25 0.25 0.28 1"/>
    <body name="valve" pos="0 0 0.0481">
      <joint name="valve" type="hinge" axis="0 0 1" damping="0.02" armature="0.001"/>
      <geom name="valve_hub" type="capsule" size="0.02 0.0075" pos="0 0 0.054" mass="0.086"
            friction="0.2 0.005 0.0001" rgba="0.9 0.9 0.9 1"/>
      {three_prongs("valve", radius=0.021, half_length=0.035, height=0.054, extra='mass="0.13"')}
    </body>"""

SCENE = SceneSpec(
    mount_pos=(0.009, 0.0, 0.335),
    mount_yaw=0.0,
    world_xml=WORLD,
    pairs=claw_object_pairs((*PRONGS, "valve_hub")),
    # No finger pairs with the world: the tips stay 4.8 cm above the stand and 9 cm above the floor.
)


def measures_toward(object_qpos: jax.Array, goal: jax.Array) -> dict[str, jax.Array]:
    """True reward -log|dtheta| (paper, App. C; 1e-10 keeps it finite as in the authors' code)."""
    angle = object_qpos[0]
    distance = angle_distance(angle, goal[0])
    return {
        "object_angle": angle,
        "true_reward": -jnp.log(distance + 1e-10),
        "eval_measure": distance,
        "success": distance < SUCCESS_ANGLE,
    }


def state_features(object_qpos: jax.Array) -> jax.Array:
    return jnp.stack([jnp.cos(object_qpos[0]), jnp.sin(object_qpos[0])])


def sample_start(key: jax.Array) -> jax.Array:
    return jax.random.uniform(key, (1,), minval=-math.pi, maxval=math.pi)


TASK = Task(
    name="valve",
    scene=SCENE,
    camera=Camera(lookat=(0.02, 0.004, 0.09), distance=0.30, azimuth=180.0, elevation=-50.0),
    goal=np.array([GOAL_ANGLE], np.float32),
    reset_goals=np.array([[-GOAL_ANGLE]], np.float32),  # the opposite angle
    initial_object_state=np.zeros(1, np.float32),
    # Eight angles 45 degrees apart, the goal among them (paper, App. C).
    eval_starts=np.linspace(-math.pi, math.pi, 8, endpoint=False, dtype=np.float32)[:, None],
    object_qpos=lambda state: state,
    measures_toward=measures_toward,
    state_features=state_features,
    sample_start=sample_start,
)
