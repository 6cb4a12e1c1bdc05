"""Bead manipulation: slide four beads on an abacus rod until two sit at each end."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from envs.scene import SceneSpec, claw_object_pairs, fingertip_pairs
from envs.task import Camera, Task

RADIUS = 0.0175
NOMINAL_X = np.array([-0.0525, -0.0175, 0.0175, 0.0525], np.float32)
ROD_HEIGHT = 0.05
STOP_FACE = 0.1175  # inner faces of the end stops
CENTRE_LIMIT = STOP_FACE - RADIUS
SIDE = 0.0475
GOAL = np.array([-SIDE, -SIDE, SIDE, SIDE], np.float32)
SUCCESS_DISTANCE = 0.02
BEADS = tuple(f"bead{i}" for i in range(4))
BEAD_COLOURS = ("0.85 0.2 0.15 1", "0.95 0.75 0.1 1", "0.15 0.65 0.25 1", "0.2 0.35 0.9 1")


def _bead(i: int) -> str:
    return f"""
    <body name="{BEADS[i]}" pos="{NOMINAL_X[i]} 0 {ROD_HEIGHT}">
      <joint name="{BEADS[i]}" type="slide" axis="1 0 0" damping="0.5"/>
      <geom name="{BEADS[i]}" type="sphere" size="{RADIUS}" rgba="{BEAD_COLOURS[i]}"/>
    </body>"""


def _stop(side: int) -> str:
    # A visible box, and an invisible plane on its inner face that the end bead collides with.
    return (
        f'<geom name="stop_box{side:+d}" type="box" size="0.01 0.01 0.01" pos="{side * 0.1275} 0 {ROD_HEIGHT}" '
        f'rgba="0.3 0.3 0.32 1"/>'
        f'<geom name="stop{side:+d}" type="plane" size="0.05 0.05 0.01" pos="{side * STOP_FACE} 0 {ROD_HEIGHT}" '
        f'zaxis="{-side} 0 0" rgba="0 0 0 0"/>'
    )


WORLD = f"""
    <geom name="floor" type="plane" size="0.4 0.4 0.01" rgba="0.55 0.5 0.45 1"/>
    <geom name="rod" type="capsule" size="0.004 0.15" pos="0 0 {ROD_HEIGHT}" zaxis="1 0 0" rgba="0.8 0.8 0.82 1"/>
    {_stop(-1)}{_stop(+1)}{"".join(_bead(i) for i in range(4))}"""

SCENE = SceneSpec(
    mount_pos=(0.0, 0.02, 0.25),
    mount_yaw=math.pi / 6,
    world_xml=WORLD,
    # Beads stay in order on the rod, so only neighbours touch, and only the end beads reach a stop.
    pairs=claw_object_pairs(BEADS) + tuple(zip(BEADS[:-1], BEADS[1:])) + ((BEADS[0], "stop-1"), (BEADS[-1], "stop+1")),
    # The fingertips hit the stops' boxes (the stops' planes are infinite: only the beads, which
    # cannot pass them, collide with those). The rod has no pairs: fingers and beads pass through
    # it, as in the authors' model (contype 2). The floor lies beyond every fingertip's reach.
    obstacle_pairs=fingertip_pairs(("stop_box-1", "stop_box+1")),
)


def measures_toward(offsets: jax.Array, goal: jax.Array) -> dict[str, jax.Array]:
    """True reward: minus the beads' mean distance to their goals (paper, App. C)."""
    distances = jnp.abs(offsets - goal)
    mean_distance = jnp.mean(distances)
    return {
        "bead_positions": NOMINAL_X + offsets,
        "true_reward": -mean_distance,
        "eval_measure": mean_distance,
        "success": jnp.all(distances < SUCCESS_DISTANCE),
    }


def sample_start(key: jax.Array) -> jax.Array:
    """Bead centres uniform over all valid orderings: in order, not overlapping, inside the stops."""
    slack = 2 * CENTRE_LIMIT - 3 * 2 * RADIUS
    gaps = jnp.sort(jax.random.uniform(key, (4,), maxval=slack))
    centres = -CENTRE_LIMIT + gaps + 2 * RADIUS * jnp.arange(4)
    return centres - NOMINAL_X


TASK = Task(
    name="beads",
    scene=SCENE,
    camera=Camera(lookat=(0.0, 0.046, -0.016), distance=0.37, azimuth=90.0, elevation=-45.0),
    goal=GOAL,
    reset_goals=np.zeros((1, 4), np.float32),  # all four beads in the middle
    initial_object_state=np.zeros(4, np.float32),
    # The eight starts of the authors' evaluation, the goal (2 left, 2 right) among them.
    eval_starts=np.array(
        [
            [-SIDE, -SIDE, -SIDE, -SIDE],
            [SIDE, SIDE, SIDE, SIDE],
            [0.0, 0.0, 0.0, 0.0],
            [-SIDE, -SIDE, -SIDE, SIDE],
            [-SIDE, SIDE, SIDE, SIDE],
            [-SIDE, -SIDE, SIDE, SIDE],
            [-SIDE, -SIDE / 2, SIDE / 2, SIDE],
            [-SIDE, 0.0, 0.0, SIDE],
        ],
        np.float32,
    ),
    object_qpos=lambda state: state,
    measures_toward=measures_toward,
    state_features=lambda offsets: offsets,
    sample_start=sample_start,
)
