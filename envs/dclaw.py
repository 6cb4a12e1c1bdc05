"""The D'Claw three-fingered hand: its MJCF and its action pipeline.

The model is written from the R3L-era D'Claw facts (link lengths, limits, servo gains), in world
coordinates with the fingers hanging down, from primitive geoms only so that the JAX renderer and
every MJX collision routine support it. Which geoms touch is declared by each scene as explicit
contact pairs: the middle link and the fingertip of each finger against the task's object, and
(`finger_pairs`) the fingers against each other.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

FINGERS = ("FF", "MF", "TH")
JOINT_NAMES = tuple(f"{f}J{j}" for f in FINGERS for j in range(3))
NUM_JOINTS = len(JOINT_NAMES)

# Finger bases sit 120 degrees apart on this radius: FF at 60, MF at -60 and TH at 180 degrees
# about the claw's axis (the authors' flipped and 30-degree-yawed mount, written out), so a camera
# on the +x side looks between FF and MF.
BASE_RADIUS = 0.062
FINGER_ANGLES = (math.pi / 3, -math.pi / 3, math.pi)
PLATE_TO_BASE = 0.010
BASE_TO_J0 = 0.01425
J0_TO_J1 = 0.0665
J1_TO_J2 = 0.068
J2_TO_TIP = 0.076
TIP_RADIUS = 0.01
TIP_HALF_LENGTH = 0.02
TIP_CENTRE = 0.056

FLEXION_LIMIT = 2.14
SERVO_KP = 2.0
CTRL_LIMITS = (0.45, 1.57, 1.57)

# Software command range (normalized action -> joint target) and the servo velocity limit.
COMMAND_HALF_RANGE = np.tile([math.pi / 2, math.pi / 3, math.pi / 2], 3).astype(np.float32)
MAX_JOINT_SPEED = 1.5  # rad/s
CONTROL_PERIOD = 0.1  # s (10 Hz)
MAX_TARGET_STEP = MAX_JOINT_SPEED * CONTROL_PERIOD

RESET_POSE = np.tile([0.0, -math.pi / 3, math.pi / 3], 3).astype(np.float32)
# The normalized action that commands the reset pose.
RESET_ACTION = RESET_POSE / COMMAND_HALF_RANGE

FINGER_RGBA = "0.75 0.75 0.78 1"
TIP_RGBA = "0.15 0.15 0.17 1"
PLATE_RGBA = "0.35 0.35 0.38 1"

# Link masses of the R3L-era model (derived there from its meshes), kept so the dynamics match.
PLATE_MASS, BASE_MASS, LINK0_MASS, LINK1_MASS, LINK2_MASS = 0.415, 0.114, 0.153, 0.164, 0.084


def collision_geoms() -> tuple[str, ...]:
    """Names of the claw geoms that may touch objects: each finger's middle link and tip."""
    return tuple(f"{f}_{part}" for f in FINGERS for part in ("link1", "tip"))


# The moving parts of a finger that another finger can touch. The first links of two fingers never
# meet each other (their J0 axes are 10.7 cm apart and only tilt them), and the brackets and the
# plate stay out of every tip's reach within the joints' command ranges: tests/test_envs.py checks
# that sampled poses bring no geom pair together that has no contact pair.
FINGER_PARTS = ("link0", "link1", "tip")


def finger_pairs() -> tuple[tuple[str, str], ...]:
    """Geom pairs of two different fingers that can touch: a real hand cannot cross its fingers."""
    return tuple(
        (f"{a}_{part_a}", f"{b}_{part_b}")
        for i, a in enumerate(FINGERS)
        for b in FINGERS[i + 1 :]
        for part_a in FINGER_PARTS
        for part_b in FINGER_PARTS
        if (part_a, part_b) != ("link0", "link0")
    )


def _finger_xml(name: str, angle: float) -> str:
    x, y = BASE_RADIUS * math.cos(angle), BASE_RADIUS * math.sin(angle)
    # Local +y points at the claw's centre, so a negative J1 bends the finger outwards.
    yaw = angle + math.pi / 2
    j0_ctrl, j1_ctrl, j2_ctrl = CTRL_LIMITS
    return (
        f"""
    <body name="{name}_base" pos="{x:.5f} {y:.5f} {-PLATE_TO_BASE}" euler="0 0 {yaw:.6f}">
      <geom name="{name}_bracket" type="box" size="0.012 0.012 0.007" pos="0 0 -0.007"
            mass="{BASE_MASS}" rgba="{PLATE_RGBA}"/>
      <body name="{name}_link0" pos="0 0 {-BASE_TO_J0}">
        <joint name="{name}J0" axis="0 1 0"/>
        <geom name="{name}_link0" type="capsule" fromto="0 0 0 0 0 {-J0_TO_J1}" size="0.011"
              mass="{LINK0_MASS}" rgba="{FINGER_RGBA}"/>
        <body name="{name}_link1" pos="0 0 {-J0_TO_J1}">
          <joint name="{name}J1" axis="1 0 0" limited="true" range="{-FLEXION_LIMIT} {FLEXION_LIMIT}"/>
          <geom name="{name}_link1" type="capsule" fromto="0 0 0 0 0 {-J1_TO_J2}" size="0.01"
                mass="{LINK1_MASS}" rgba="{FINGER_RGBA}"/>
          <body name="{name}_link2" pos="0 0 {-J1_TO_J2}">
            <joint name="{name}J2" axis="1 0 0" limited="true" range="{-FLEXION_LIMIT} {FLEXION_LIMIT}"/>
            <geom name="{name}_tip" type="capsule" pos="0 0 {-TIP_CENTRE}" size="{TIP_RADIUS} {TIP_HALF_LENGTH}"
                  mass="{LINK2_MASS}" friction="0.2 0.005 0.0001" rgba="{TIP_RGBA}"/>
            <site name="{name}_tip" pos="0 0 {-J2_TO_TIP}"/>
          </body>
        </body>
      </body>
    </body>""",
        (
            f'<position name="{name}J0" joint="{name}J0" kp="{SERVO_KP}" ctrlrange="{-j0_ctrl} {j0_ctrl}"/>'
            f'<position name="{name}J1" joint="{name}J1" kp="{SERVO_KP}" ctrlrange="{-j1_ctrl} {j1_ctrl}"/>'
            f'<position name="{name}J2" joint="{name}J2" kp="{SERVO_KP}" ctrlrange="{-j2_ctrl} {j2_ctrl}"/>'
        ),
    )


def claw_xml(mount_pos: tuple[float, float, float], mount_yaw: float = 0.0) -> tuple[str, str]:
    """The claw's body tree mounted at `mount_pos`, and its nine position servos."""
    bodies, actuators = zip(*(_finger_xml(n, a) for n, a in zip(FINGERS, FINGER_ANGLES)))
    px, py, pz = mount_pos
    body = f"""
  <body name="claw" pos="{px} {py} {pz}" euler="0 0 {mount_yaw}">
    <geom name="claw_plate" type="ellipsoid" size="0.075 0.075 0.0065" mass="{PLATE_MASS}"
          rgba="{PLATE_RGBA}"/>{"".join(bodies)}
  </body>"""
    return body, "\n    ".join(actuators)


def action_to_ctrl(action: jnp.ndarray, claw_qpos: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """The D'Claw action pipeline, in the authors' order.

    Non-finite entries become 0, the action is clipped to [-1, 1] and scaled to joint targets
    a * (pi/2, pi/3, pi/2), and each target is moved to within MAX_TARGET_STEP of the current
    joint angle (the servos' 1.5 rad/s limit over one 0.1 s control step). The servos' ctrlrange
    clamps what is left. Returns (ctrl, the clipped normalized action, whether any entry was
    non-finite).
    """
    finite = jnp.isfinite(action)
    clean = jnp.clip(jnp.where(finite, action, 0.0), -1.0, 1.0)
    target = clean * COMMAND_HALF_RANGE
    target = jnp.clip(target, claw_qpos - MAX_TARGET_STEP, claw_qpos + MAX_TARGET_STEP)
    return target, clean, ~jnp.all(finite)
