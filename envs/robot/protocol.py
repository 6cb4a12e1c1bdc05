"""What a position-controlled hand with a camera offers at 10 Hz, and the clocks that pace it.

A `Robot` reads its joint angles, takes joint targets (radians, in the simulator's joint order:
FF, MF, TH, each J0, J1, J2), grabs a camera frame at the task's image size, and holds. The
normalized actions of a policy become targets through the simulator's own action pipeline
(`action_to_targets`), and the actor's safety wrapper (`envs.robot.safety`) is what parks the hand
and keeps the targets within the model's limits, for every robot alike.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Protocol

import jax
import mujoco
import numpy as np

from envs import dclaw

PERIOD = dclaw.CONTROL_PERIOD


class RobotError(RuntimeError):
    """A robot, port, camera or setting that cannot be used; raised before anything moves."""


class Clock(Protocol):
    """Robot time in seconds. `sleep_until` waits until robot time `t`."""

    def now(self) -> float: ...

    def sleep_until(self, t: float) -> None: ...


class Robot(Protocol):
    clock: Clock  # the robot's time: the wall clock on hardware, the twin's own (faster, or manual)

    def read_joints(self) -> np.ndarray:
        """float32 (9,): the joint angles, radians."""
        ...

    def send_targets(self, targets: np.ndarray) -> None:
        """Position-servo targets for the nine joints, radians."""
        ...

    def grab_frame(self) -> np.ndarray | None:
        """uint8 (size, size, 3) RGB, or None when the camera dropped the frame."""
        ...

    def close(self) -> None: ...


def hold(robot: Robot) -> np.ndarray:
    """Send the joints' present angles as their targets, so the hand stops where it is; returns them."""
    joints = robot.read_joints()
    robot.send_targets(joints)
    return joints


_action_to_ctrl = jax.jit(dclaw.action_to_ctrl)


def action_to_targets(action: np.ndarray, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """The simulator's action pipeline (`envs.dclaw.action_to_ctrl`) on host arrays: joint targets,
    the clipped normalized action, and whether any entry was non-finite."""
    action = np.asarray(action, np.float32)
    if action.shape != (dclaw.NUM_JOINTS,):
        raise ValueError(f"a robot's action has shape ({dclaw.NUM_JOINTS},), got {action.shape}")
    targets, clean, non_finite = _action_to_ctrl(action, np.asarray(joints, np.float32))
    return np.asarray(targets), np.asarray(clean), bool(non_finite)


def joint_limits(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) float32 (9,): the targets the model's servos accept, each actuator's ctrlrange
    narrowed to its joint's range where the joint is limited."""
    low, high = model.actuator_ctrlrange[: dclaw.NUM_JOINTS].T.astype(np.float32)
    joints = model.actuator_trnid[: dclaw.NUM_JOINTS, 0]
    limited = model.jnt_limited[joints].astype(bool)
    jnt_low, jnt_high = model.jnt_range[joints].T
    low = np.where(limited, np.maximum(low, jnt_low), low).astype(np.float32)
    high = np.where(limited, np.minimum(high, jnt_high), high).astype(np.float32)
    return low, high


@dataclasses.dataclass
class WallClock:
    """Wall-clock time, run `speed` times faster: a robot second lasts 1 / speed wall seconds."""

    speed: float = 1.0
    start: float = dataclasses.field(default_factory=time.monotonic)

    def __post_init__(self):
        if not (math.isfinite(self.speed) and self.speed > 0):
            raise RobotError(f"clock speed must be a positive number, got {self.speed}")

    def now(self) -> float:
        return (time.monotonic() - self.start) * self.speed

    def sleep_until(self, t: float) -> None:
        time.sleep(max(0.0, (t - self.now()) / self.speed))


@dataclasses.dataclass
class ManualClock:
    """Unpaced time for tests: waiting moves time forward at once, and nothing else does."""

    t: float = 0.0

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)
