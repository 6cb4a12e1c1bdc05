"""The actor's safety layer: always on, between the policy and any `Robot`, twin or hardware.

* Every target is clipped to the model's joint limits (`protocol.joint_limits`) and to within
  `max_step` of the target sent before it.
* A watchdog (`SafeRobot.check`, polled by `start_watchdog`'s thread) holds the hand where it is
  when no action has arrived within `deadline`, until the next one does.
* A stop file or a signal (`stop_on_signals`) parks the hand: it is sent the reset pose as the
  authors' reset-free env does between its episodes, through the same action pipeline, until it
  gets there, and then no action moves it again.

Every event is kept in `SafeRobot.events` and logged with its cause. A clip is an event where it
begins on a joint, not on every step it lasts: the J0 targets of a policy's full-range actions lie
beyond the servos' range on most steps, as in the simulator, where MuJoCo clips them silently.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import signal
import threading

import numpy as np

from envs import dclaw
from envs.robot.protocol import PERIOD, Robot, RobotError, action_to_targets, hold

log = logging.getLogger(__name__)


class RobotStopped(RuntimeError):
    """The hand was parked on a stop request; the cause says which."""


@dataclasses.dataclass(frozen=True)
class SafetyConfig:
    """max_step: the largest change of a joint's target from one action to the next (radians).
    Mapped targets lie within 0.15 rad of the joint, so successive ones differ by at most 0.3 rad
    plus the joint's own motion in a step (at most 0.15 rad at the servos' 1.5 rad/s): a larger
    change is a fault, such as a glitched encoder reading, never a policy's choice.
    deadline: seconds without an action before the watchdog holds the hand.
    stop_file: a path whose existence parks the hand.
    park_tolerance: how close (radians, every joint) to the reset pose counts as parked; in the
        simulator the weak (kp = 2) servos leave J1 about 0.05 rad short of it under gravity.
    park_timeout: seconds of parking after which the hand is held wherever it got to.
    """

    max_step: float = 3 * dclaw.MAX_TARGET_STEP
    deadline: float = 3 * PERIOD
    stop_file: str | None = None
    park_tolerance: float = 0.1
    park_timeout: float = 5.0

    def __post_init__(self):
        if not (math.isfinite(self.max_step) and self.max_step > 0):
            raise RobotError(f"safety max_step must be a positive angle, got {self.max_step}")
        if not (math.isfinite(self.deadline) and self.deadline >= PERIOD):
            raise RobotError(
                f"safety deadline={self.deadline * 1000:g} ms is shorter than the {PERIOD * 1000:g} ms control "
                "period: the watchdog would hold the hand between every two actions"
            )
        if not self.park_tolerance > 0 or not self.park_timeout >= PERIOD:
            raise RobotError("safety park_tolerance must be positive and park_timeout at least one control period")


@dataclasses.dataclass(frozen=True)
class SafetyEvent:
    time: float  # robot seconds
    kind: str  # non_finite_action, joint_range, step_limit, watchdog_hold, stop, parked, park_timeout
    cause: str


def clip_targets(
    targets: np.ndarray, last: np.ndarray, low: np.ndarray, high: np.ndarray, max_step: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`targets` within [low, high] and within `max_step` of `last`; also which joints each clip changed."""
    in_range = np.clip(targets, low, high)
    safe = np.clip(in_range, last - max_step, last + max_step)
    return safe.astype(np.float32), in_range != targets, safe != in_range


class SafeRobot:
    """`robot` behind the safety layer; `limits` are (low, high) joint targets (`joint_limits`).

    Construction holds the hand where it is. The actor calls `act` once per control step, and
    `start_watchdog` (or its own loop) polls `check`.
    """

    def __init__(self, robot: Robot, limits: tuple[np.ndarray, np.ndarray], config: SafetyConfig = SafetyConfig()):
        self.robot, self.config, self.clock = robot, config, robot.clock
        self.low, self.high = (np.asarray(x, np.float32) for x in limits)
        self.events: list[SafetyEvent] = []
        self.stopped = False
        self.holding = False
        self._stop_cause: str | None = None
        self._active_clips: set[tuple[str, int]] = set()
        # The watchdog's thread, the actor and a signal's parking all drive the robot.
        self._lock = threading.RLock()
        with self._lock:
            self.last_target = np.clip(hold(robot), self.low, self.high)
            self.last_action_time = self.clock.now()

    def _event(self, kind: str, cause: str) -> None:
        self.events.append(SafetyEvent(self.clock.now(), kind, cause))
        log.warning("robot safety: %s: %s", kind, cause)

    def _send(self, targets: np.ndarray) -> None:
        safe, out_of_range, too_far = clip_targets(targets, self.last_target, self.low, self.high, self.config.max_step)
        clips = {("joint_range", int(j)) for j in np.flatnonzero(out_of_range)}
        clips |= {("step_limit", int(j)) for j in np.flatnonzero(too_far)}
        for kind, j in sorted(clips - self._active_clips):
            if kind == "joint_range":
                bounds = f"[{self.low[j]:.3g}, {self.high[j]:.3g}]"
                self._event(kind, f"{dclaw.JOINT_NAMES[j]} target {targets[j]:.3f} rad clipped to the model's {bounds}")
            else:
                change = abs(float(targets[j] - self.last_target[j]))
                self._event(
                    kind, f"{dclaw.JOINT_NAMES[j]} target moved {change:.3f} rad, limited to {self.config.max_step:.3g}"
                )
        self._active_clips = clips
        self.robot.send_targets(safe)
        self.last_target = safe

    def act(self, action: np.ndarray) -> np.ndarray:
        """Send the normalized `action` through the simulator's pipeline and the safety clips;
        returns the clipped normalized action (the `last_action` observation). Raises
        `RobotStopped` once the hand has been parked."""
        with self._lock:
            self._park_if_asked()
            self.raise_if_parked()
            targets, clean, non_finite = action_to_targets(action, self.robot.read_joints())
            if non_finite:
                self._event("non_finite_action", "an action with non-finite entries; they were set to 0")
            self._send(targets)
            self.last_action_time, self.holding = self.clock.now(), False
            return clean

    def raise_if_parked(self) -> None:
        """`RobotStopped` once the hand has been parked, by `act` or by the watchdog's `check`."""
        if self.stopped:
            raise RobotStopped(f"the hand is parked: {self._stop_cause}")

    def check(self) -> None:
        """The watchdog's poll: park on a stop request; hold when the last action is too old."""
        with self._lock:
            self._park_if_asked()
            late = self.clock.now() - self.last_action_time
            if not (self.stopped or self.holding) and late > self.config.deadline:
                self._event(
                    "watchdog_hold", f"no action for {late * 1000:.0f} ms (deadline {self.config.deadline * 1000:g} ms)"
                )
                self._send(self.robot.read_joints())
                self.holding = True

    def request_stop(self, cause: str) -> None:
        """Ask for the hand to be parked at the next `act` or `check`; safe from a signal handler."""
        self._stop_cause = self._stop_cause or cause

    def _park_if_asked(self) -> None:
        if self.stopped:
            return
        cause = self._stop_cause
        if cause is None and self.config.stop_file and os.path.exists(self.config.stop_file):
            cause = f"stop file {self.config.stop_file} exists"
        if cause is not None:
            self._park(cause)

    def _park(self, cause: str) -> None:
        self._stop_cause = cause
        self._event("stop", cause)
        deadline = self.clock.now() + self.config.park_timeout
        next_step = self.clock.now()
        while True:
            joints = self.robot.read_joints()
            if np.all(np.abs(joints - dclaw.RESET_POSE) <= self.config.park_tolerance):
                self._event("parked", f"at the reset pose, after: {cause}")
                break
            if self.clock.now() >= deadline:
                self._event("park_timeout", f"not at the reset pose after {self.config.park_timeout:g} s; holding")
                self._send(self.robot.read_joints())
                break
            self._send(action_to_targets(dclaw.RESET_ACTION, joints)[0])
            next_step += PERIOD
            self.clock.sleep_until(next_step)
        self.stopped = True

    def start_watchdog(self, poll: float) -> threading.Event:
        """Poll `check` every `poll` wall seconds on a daemon thread, until the returned event is set."""
        done = threading.Event()

        def run():
            while not done.wait(poll):
                try:
                    self.check()
                except Exception:  # a failed poll must not end the watchdog: the next one may succeed
                    log.exception("robot safety: the watchdog's check failed")

        threading.Thread(target=run, name="robot-watchdog", daemon=True).start()
        return done


def stop_on_signals(safe: SafeRobot, signals=(signal.SIGINT, signal.SIGTERM)) -> dict:
    """Park `safe`'s hand on any of `signals`; returns the handlers they replaced."""

    def handler(number, _frame):
        safe.request_stop(f"signal {signal.Signals(number).name}")

    return {s: signal.signal(s, handler) for s in signals}
