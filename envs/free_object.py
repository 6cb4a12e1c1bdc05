"""Free object repositioning: push a three-pronged object on a table to (0, 0) with yaw -pi/2."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from envs.scene import SceneSpec, claw_object_pairs, fingertip_pairs, prong_names, three_prongs
from envs.task import Camera, Task, angle_distance

GOAL = np.array([0.0, 0.0, -math.pi / 2], np.float32)
FLOOR_HEIGHT = 0.01
REST_HEIGHT = FLOOR_HEIGHT + 0.0001  # object frame height when it lies flat
WALL_FACE = 0.145  # inner faces of the walls: the arena is 29 x 29 cm
POSITION_SCALE = 0.25  # m, the paper's normalisation of the position error in the pose distance
SUCCESS_POSE_DISTANCE = 0.15  # the paper's Fig. 4 threshold
START_RANGE = 0.08
PRONG_TIP_RADIUS = 0.071  # from the object's axis to the centre of a prong's end sphere
PRONG_RADIUS = 0.019
AT_WALL = 0.005  # m: a prong this close to a wall counts as touching it
PRONGS = prong_names("object")
PRONG_TIPS = tuple(f"object_tip{i}" for i in range(3))
WALLS = tuple(f"wall_{side}" for side in ("px", "nx", "py", "ny"))


def _prong_tips() -> str:
    # Only the outer end of a prong can reach a wall, and a sphere there (invisible, massless) meets
    # a plane in one contact where the capsule needs two.
    return "".join(
        f'<geom name="{name}" type="sphere" size="{PRONG_RADIUS}" '
        f'pos="{PRONG_TIP_RADIUS * math.cos(2 * math.pi * i / 3):.5f} '
        f'{PRONG_TIP_RADIUS * math.sin(2 * math.pi * i / 3):.5f} 0.019" mass="0" rgba="0 0 0 0"/>'
        for i, name in enumerate(PRONG_TIPS)
    )


def _wall(name: str, axis: int, sign: int) -> str:
    # A visible box rising 4 cm above the floor, as high as the object (so the camera sees over the
    # near wall), and an invisible plane on its inner face that the object collides with.
    centre, face, normal, size = [0.0, 0.0], [0.0, 0.0], [0, 0], ["0.155", "0.155"]
    centre[axis], face[axis], normal[axis], size[axis] = sign * 0.15, sign * WALL_FACE, -sign, "0.005"
    return (
        f'<geom name="{name}_box" type="box" size="{size[0]} {size[1]} 0.04" '
        f'pos="{centre[0]} {centre[1]} {FLOOR_HEIGHT}" rgba="0.6 0.45 0.3 1"/>'
        f'<geom name="{name}" type="plane" size="0.2 0.2 0.01" pos="{face[0]} {face[1]} {FLOOR_HEIGHT}" '
        f'zaxis="{normal[0]} {normal[1]} 0" rgba="0 0 0 0"/>'
    )


WORLD = f"""
    <geom name="floor" type="plane" size="0.4 0.4 0.01" pos="0 0 {FLOOR_HEIGHT}" friction="0.1 0.005 0.0001"
          rgba="0.75 0.62 0.45 1"/>
    {"".join(_wall(name, axis, sign) for name, (axis, sign) in zip(WALLS, ((0, 1), (0, -1), (1, 1), (1, -1))))}
    <body name="object" pos="0 0 {REST_HEIGHT}">
      <freejoint name="object"/>
      {three_prongs("object", radius=0.019, half_length=0.033, height=0.019)}{_prong_tips()}
    </body>"""

SCENE = SceneSpec(
    mount_pos=(0.01, 0.0, 0.255),
    mount_yaw=0.0,
    world_xml=WORLD,
    pairs=claw_object_pairs(PRONGS)
    + tuple((prong, "floor") for prong in PRONGS)
    + tuple((tip, wall) for tip in PRONG_TIPS for wall in WALLS),
    # The fingertips hit the walls' boxes: the walls' planes are infinite, and a finger can reach
    # over a wall. The floor has no finger pairs: a straight finger, the lowest a tip goes, ends
    # 0.25 mm above it.
    obstacle_pairs=fingertip_pairs(tuple(f"{wall}_box" for wall in WALLS)),
)


def yaw_of(quat: jax.Array) -> jax.Array:
    w, x, y, z = quat
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def object_qpos(pose: jax.Array) -> jax.Array:
    """(x, y, yaw) -> free-joint qpos of the object lying flat."""
    x, y, yaw = pose
    return jnp.stack([x, y, REST_HEIGHT, jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])


def measures_toward(qpos: jax.Array, goal: jax.Array) -> dict[str, jax.Array]:
    """True reward -2 log||dxy|| - log|dtheta| (paper, App. C), with the authors' offsets
    (0.01 m, 0.005 rad) so it stays finite at the goal; pose distance ||dxy||/0.25 m + |dtheta|/pi."""
    xy, yaw = qpos[:2], yaw_of(qpos[3:7])
    position_error = jnp.linalg.norm(xy - goal[:2])
    angle_error = angle_distance(yaw, goal[2])
    pose_distance = position_error / POSITION_SCALE + angle_error / math.pi
    return {
        "object_pose": jnp.concatenate([xy, yaw[None]]),
        "object_height": qpos[2],
        "true_reward": -2 * jnp.log(position_error + 0.01) - jnp.log(angle_error + 0.005),
        "eval_measure": pose_distance,
        "success": pose_distance < SUCCESS_POSE_DISTANCE,
    }


def wall_clearance(pose: jax.Array) -> jax.Array:
    """The gap (m) between the object lying flat at `pose` (x, y, yaw) and the nearest wall: from
    the outer end of its nearest prong, 0 where a prong touches a wall."""
    angles = pose[2] + 2 * math.pi * jnp.arange(3) / 3
    tips = pose[:2] + PRONG_TIP_RADIUS * jnp.stack([jnp.cos(angles), jnp.sin(angles)], axis=-1)
    return WALL_FACE - PRONG_RADIUS - jnp.max(jnp.abs(tips))


def diagnostics(metrics: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """Where the object is: its distance (m) and yaw error (rad) from the goal, and whether a prong
    touches a wall (a reset-free run's object spends most steps there under random actions)."""
    pose = metrics["object_pose"]
    return {
        "goal_distance": jnp.linalg.norm(pose[:2] - GOAL[:2]),
        "yaw_error": angle_distance(pose[2], GOAL[2]),
        "at_wall": (wall_clearance(pose) < AT_WALL).astype(jnp.float32),
    }


def state_features(qpos: jax.Array) -> jax.Array:
    yaw = yaw_of(qpos[3:7])
    return jnp.stack([qpos[0], qpos[1], jnp.cos(yaw), jnp.sin(yaw)])


def sample_start(key: jax.Array) -> jax.Array:
    key_xy, key_yaw = jax.random.split(key)
    xy = jax.random.uniform(key_xy, (2,), minval=-START_RANGE, maxval=START_RANGE)
    yaw = jax.random.uniform(key_yaw, (1,), minval=-math.pi, maxval=math.pi)
    return jnp.concatenate([xy, yaw])


_PI = math.pi
TASK = Task(
    name="free_object",
    scene=SCENE,
    camera=Camera(lookat=(0.04, 0.008, 0.026), distance=0.38, azimuth=180.0, elevation=-36.0),
    goal=GOAL,
    # The three reset states the paper pairs with the goal, one per reset-controller run (App. C).
    reset_goals=np.array([[0.05, 0.05, _PI / 2], [0.0, 0.0, -_PI / 6], [-0.04, -0.04, -_PI / 2]], np.float32),
    initial_object_state=np.zeros(3, np.float32),
    # The paper's 15 starts: the goal, three more yaws at the centre, and eleven poses spread over
    # the arena and the yaw circle, each clear of the walls and of the claw in its reset pose.
    eval_starts=np.array(
        [
            [0.0, 0.0, -_PI / 2],
            [0.0, 0.0, 0.0],
            [0.0, 0.0, _PI / 2],
            [0.0, 0.0, _PI],
            [0.05, 0.05, _PI / 4],
            [-0.05, 0.05, 3 * _PI / 4],
            [-0.05, -0.05, -3 * _PI / 4],
            [0.05, -0.05, -_PI / 4],
            [0.05, 0.0, _PI],
            [-0.05, 0.0, 0.0],
            [0.0, 0.05, -_PI / 2],
            [0.0, -0.05, _PI / 2],
            [0.03, -0.03, 2 * _PI / 3],
            [-0.03, 0.03, -2 * _PI / 3],
            [0.025, 0.04, -_PI / 6],
        ],
        np.float32,
    ),
    object_qpos=object_qpos,
    measures_toward=measures_toward,
    state_features=state_features,
    sample_start=sample_start,
    diagnostics=diagnostics,
)
