"""The D'Claw's nine Dynamixel X-series servos, in position mode, behind the `Robot` protocol.

Targets and readings are the simulator's joint angles: the servos' raw angle (4096 ticks a turn)
plus the D'Claw's calibration offsets (ROBEL's: -pi/2 for J0, -pi for J1 and J2, sign +1), so
that the same action pipeline and limits hold on both. Each control step is one Sync Write of the
nine goal positions and one Sync Read of the nine present positions.

Needs the optional extra `robot` (`pip install 'r3l_jax[robot]'`) for the serial port.
"""

from __future__ import annotations

import math

import numpy as np

from envs import dclaw
from envs.robot.dynamixel import (
    BROADCAST_ID,
    STATUS,
    SYNC_READ,
    SYNC_WRITE,
    Bus,
    packet,
    sync_read_params,
    sync_write_params,
)
from envs.robot.protocol import PERIOD, Clock, RobotError, WallClock

# Motor ids of FF, MF and TH, J0 to J2 each (the simulator's joint order).
DCLAW_IDS = (10, 11, 12, 20, 21, 22, 30, 31, 32)
# X-series control table (XM430, XH430 and XC430 share it).
OPERATING_MODE, TORQUE_ENABLE, GOAL_POSITION, PRESENT_POSITION = 11, 64, 116, 132
POSITION_MODE = 3
POSITION_SIZE = 4
TICKS_PER_TURN = 4096
CALIBRATION_OFFSET = np.tile([-math.pi / 2, -math.pi, -math.pi], 3)
BAUD_RATE = 1_000_000
# The X series' factory Return Delay Time: each servo waits this long before it answers.
RETURN_DELAY = 500e-6
# Of a control period, the share the bus may take: the rest is the policy's and the camera's.
BUS_BUDGET = 0.5


def ticks_to_joints(ticks: np.ndarray) -> np.ndarray:
    return (np.asarray(ticks) * (2 * math.pi / TICKS_PER_TURN) + CALIBRATION_OFFSET).astype(np.float32)


def joints_to_ticks(joints: np.ndarray) -> np.ndarray:
    return np.rint((np.asarray(joints, np.float64) - CALIBRATION_OFFSET) * (TICKS_PER_TURN / (2 * math.pi))).astype(int)


def bus_time_per_step(baud: int, ids: tuple[int, ...] = DCLAW_IDS) -> float:
    """Seconds a control step keeps the bus busy at `baud`: the Sync Read, every servo's answer
    after its return delay, and the Sync Write; 10 bits a byte (start, 8 data, stop)."""
    read = len(packet(BROADCAST_ID, SYNC_READ, sync_read_params(PRESENT_POSITION, POSITION_SIZE, ids)))
    answers = len(ids) * len(packet(ids[0], STATUS, bytes(1 + POSITION_SIZE)))
    write = len(
        packet(BROADCAST_ID, SYNC_WRITE, sync_write_params(GOAL_POSITION, POSITION_SIZE, dict.fromkeys(ids, 0)))
    )
    return (read + answers + write) * 10 / baud + len(ids) * RETURN_DELAY


def check_baud(baud: int, speed: float = 1.0) -> None:
    """Refuse a baud rate at which the bus cannot keep the control rate."""
    busy, period = bus_time_per_step(baud), PERIOD / speed
    if busy > BUS_BUDGET * period:
        raise RobotError(
            f"baud rate {baud}: one control step keeps the D'Claw's bus busy for {busy * 1000:.3g} ms, more than "
            f"{BUS_BUDGET:.0%} of its {period * 1000:g} ms period"
        )


class DClaw:
    """The hand on `bus` (a `dynamixel.Bus`), with `camera` (any object with `grab()` and
    `close()`, such as `envs.robot.camera.OpenCVCamera`) for its frames.

    Construction checks that every servo answers, puts each in position mode with its goal at its
    present position (so nothing moves when its torque comes on) and switches the torque on.
    """

    def __init__(self, bus: Bus, camera=None, ids: tuple[int, ...] = DCLAW_IDS, clock: Clock | None = None):
        if len(ids) != dclaw.NUM_JOINTS:
            raise RobotError(f"the D'Claw has {dclaw.NUM_JOINTS} servos, got ids {ids}")
        self.bus, self.camera, self.ids = bus, camera, tuple(ids)
        self.clock = clock if clock is not None else WallClock()
        missing = [i for i in self.ids if not bus.ping(i)]
        if missing:
            raise RobotError(f"D'Claw servos {missing} do not answer (ids, baud rate and power?)")
        for i in self.ids:  # one answered write each, so a refused setting raises here
            bus.write(i, TORQUE_ENABLE, b"\x00")
            bus.write(i, OPERATING_MODE, bytes([POSITION_MODE]))
        present = bus.sync_read(PRESENT_POSITION, POSITION_SIZE, self.ids)
        bus.sync_write(GOAL_POSITION, POSITION_SIZE, present)
        for i in self.ids:
            bus.write(i, TORQUE_ENABLE, b"\x01")

    def read_joints(self) -> np.ndarray:
        ticks = self.bus.sync_read(PRESENT_POSITION, POSITION_SIZE, self.ids)
        return ticks_to_joints([ticks[i] for i in self.ids])

    def send_targets(self, targets: np.ndarray) -> None:
        ticks = joints_to_ticks(targets)
        self.bus.sync_write(GOAL_POSITION, POSITION_SIZE, {i: int(t) for i, t in zip(self.ids, ticks)})

    def grab_frame(self) -> np.ndarray | None:
        if self.camera is None:
            raise RobotError("this D'Claw was opened without a camera")
        return self.camera.grab()

    def close(self) -> None:
        """Close the camera and the port. The torque stays on, so the servos hold their last goal."""
        if self.camera is not None:
            self.camera.close()
        self.bus.port.closePort()


def open_port(name: str, baud: int = BAUD_RATE):
    """The SDK's `PortHandler` on the serial device `name`, open at `baud`."""
    check_baud(baud)
    try:
        from dynamixel_sdk import PortHandler
    except ImportError as error:
        raise RobotError("the D'Claw driver needs dynamixel-sdk: pip install 'r3l_jax[robot]'") from error
    port = PortHandler(name)
    try:
        opened = port.setBaudRate(baud)
    except OSError as error:  # serial.SerialException is an OSError
        raise RobotError(f"cannot open the D'Claw's port {name!r}: {error}") from error
    if not opened:
        raise RobotError(f"the D'Claw's port {name!r} does not support baud rate {baud}")
    return port


def open_dclaw(port: str, baud: int = BAUD_RATE, camera=None) -> DClaw:
    """The D'Claw on the serial device `port` (e.g. /dev/ttyUSB0), with `camera` for its frames."""
    handler = open_port(port, baud)
    try:
        return DClaw(Bus(handler), camera)
    except Exception:
        handler.closePort()
        raise
