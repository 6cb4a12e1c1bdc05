"""The robot path: Protocol 2.0 packets, the D'Claw driver to the wire, the camera, the digital
twin, the safety layer and the statistics of a control loop's period."""

import os
import signal
import struct
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import dclaw
from envs.robot import dynamixel as dxl
from envs.robot.dclaw_driver import DCLAW_IDS, DClaw, check_baud, joints_to_ticks, open_dclaw, ticks_to_joints
from envs.robot.protocol import ManualClock, RobotError, WallClock, action_to_targets, joint_limits
from envs.robot.safety import RobotStopped, SafeRobot, SafetyConfig, stop_on_signals
from envs.robot.timing import StepTimes, period_statistics, period_summary, wall_period
from envs.robot.twin import Twin, TwinConfig, make_twin

H = bytes.fromhex

# Packets of the Protocol 2.0 documentation (ROBOTIS e-Manual): each instruction and status packet
# as it appears there, CRC included.
DOCUMENTED = {
    "ping id 1": (dxl.packet(1, dxl.PING), "FF FF FD 00 01 03 00 01 19 4E"),
    "torque on id 1": (dxl.packet(1, dxl.WRITE, H("40 00 01")), "FF FF FD 00 01 06 00 03 40 00 01 DB 66"),
    "sync read 132 x4, ids 1 2": (
        dxl.packet(dxl.BROADCAST_ID, dxl.SYNC_READ, dxl.sync_read_params(132, 4, (1, 2))),
        "FF FF FD 00 FE 09 00 82 84 00 04 00 01 02 CE FA",
    ),
    "sync write 116 x4, 1:150 2:170": (
        dxl.packet(dxl.BROADCAST_ID, dxl.SYNC_WRITE, dxl.sync_write_params(116, 4, {1: 150, 2: 170})),
        "FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00 82 87",
    ),
}


@pytest.fixture(scope="module")
def env():
    """The valve on the C engine, with small images: compiled once for every twin of the module."""
    return envs.load("valve", physics="c", num_threads=1, image_size=16, supersample=1)


@pytest.mark.parametrize("name", DOCUMENTED)
def test_packets_are_the_documented_bytes(name):
    built, documented = DOCUMENTED[name]
    assert built == H(documented)


def test_documented_status_packets_parse_and_a_bad_crc_raises():
    assert dxl.parse_status(H("FF FF FD 00 01 08 00 55 00 A6 00 00 00 8C C0")) == (1, 0, H("A6 00 00 00"))
    assert dxl.parse_status(H("FF FF FD 00 02 08 00 55 00 1F 08 00 00 BA BE")) == (2, 0, H("1F 08 00 00"))
    assert dxl.parse_status(H("FF FF FD 00 01 04 00 55 00 A1 0C")) == (1, 0, b"")
    with pytest.raises(dxl.DynamixelError, match="bad CRC"):
        dxl.parse_status(H("FF FF FD 00 01 04 00 55 00 A1 0D"))


def test_a_header_inside_a_packet_is_stuffed_and_counted():
    params = H("FF FF FD 01")
    raw = dxl.packet(7, dxl.STATUS, H("00") + params)
    assert H("FF FF FD FD 01") in raw[7:] and struct.unpack_from("<H", raw, 5)[0] == len(raw) - 7
    assert raw[7:].count(H("FF FF FD")) == 1  # only the stuffed one, never a bare header
    assert dxl.parse_status(raw) == (7, 0, params)
    assert dxl.unstuff(dxl.stuff(H("FF FF FD FD FF FF FD"))) == H("FF FF FD FD FF FF FD")


class FakeServos:
    """A serial port with X-series servos behind it. It checks every packet written to it
    independently of the driver (header, length, CRC) and answers as the servos would."""

    def __init__(self, ticks: dict[int, int]):
        self.tables = {i: bytearray(256) for i in ticks}
        for i, t in ticks.items():
            self.tables[i][132:136] = t.to_bytes(4, "little", signed=True)
        self.written: list[bytes] = []
        self.replies = b""

    def writePort(self, raw):  # noqa: N802 - the SDK PortHandler's names
        raw = bytes(raw)
        assert raw[:4] == H("FF FF FD 00"), raw.hex(" ")
        (length,) = struct.unpack_from("<H", raw, 5)
        assert len(raw) == 7 + length, "the length field counts instruction, params and CRC"
        assert struct.unpack_from("<H", raw, len(raw) - 2)[0] == dxl.crc16(raw[:-2]), "CRC-16"
        self.written.append(raw)
        servo, instruction, params = raw[4], raw[7], dxl.unstuff(raw[8:-2])
        if instruction == dxl.PING and servo in self.tables:
            self.replies += dxl.packet(servo, dxl.STATUS, H("00 06 04 26"))
        elif instruction == dxl.WRITE and servo in self.tables:
            (address,) = struct.unpack_from("<H", params)
            self.tables[servo][address : address + len(params) - 2] = params[2:]
            self.replies += dxl.packet(servo, dxl.STATUS, H("00"))
        elif instruction == dxl.SYNC_WRITE:
            address, size = struct.unpack_from("<HH", params)
            for k in range(4, len(params), 1 + size):
                self.tables[params[k]][address : address + size] = params[k + 1 : k + 1 + size]
        elif instruction == dxl.SYNC_READ:
            address, size = struct.unpack_from("<HH", params)
            for i in params[4:]:
                if i in self.tables:
                    self.replies += dxl.packet(i, dxl.STATUS, H("00") + bytes(self.tables[i][address : address + size]))
        return len(raw)

    def readPort(self, length):  # noqa: N802
        data, self.replies = self.replies[:length], self.replies[length:]
        return data

    def clearPort(self):  # noqa: N802
        self.replies = b""

    def closePort(self):  # noqa: N802
        pass

    def value(self, servo, address, size):
        return int.from_bytes(self.tables[servo][address : address + size], "little", signed=True)


def test_a_stray_byte_is_skipped_and_a_servo_error_is_named():
    servos = FakeServos({1: -100})
    write = servos.writePort

    def noisy_line(raw):
        written = write(raw)
        servos.replies = H("00 FF") + servos.replies
        return written

    servos.writePort = noisy_line
    assert dxl.Bus(servos).sync_read(132, 4, (1,)) == {1: -100}
    with pytest.raises(dxl.DynamixelError, match="servo 1 reports access error"):
        dxl.check_status(dxl.Status(1, 7, b""), 1)
    with pytest.raises(dxl.DynamixelError, match="hardware alert"):
        dxl.check_status(dxl.Status(1, 0x80, b""), 1)


def test_calibration_round_trips_and_centres_the_joints():
    assert list(joints_to_ticks(np.zeros(9))) == [1024, 2048, 2048] * 3
    joints = dclaw.RESET_POSE
    assert np.abs(ticks_to_joints(joints_to_ticks(joints)) - joints).max() <= np.pi / 4096


def test_dclaw_driver_to_the_wire(env):
    start = joints_to_ticks(dclaw.RESET_POSE)
    servos = FakeServos(dict(zip(DCLAW_IDS, map(int, start))))
    hand = DClaw(dxl.Bus(servos), clock=ManualClock())
    # Set-up: every servo pinged, torque off, position mode, goal at present, torque on.
    for i, ticks in zip(DCLAW_IDS, start):
        assert servos.value(i, 11, 1) == 3 and servos.value(i, 64, 1) == 1 and servos.value(i, 116, 4) == ticks
    assert [p[7] for p in servos.written[:9]] == [dxl.PING] * 9

    limits = joint_limits(env.mj_model)
    safe = SafeRobot(hand, limits)
    servos.written.clear()
    action = np.array([1, -1, 0.5, 0, 0.2, -0.3, -1, 1, 1], np.float32)
    safe.act(action)
    read, write = servos.written
    assert read == H("FF FF FD 00 FE 10 00 82 84 00 04 00 0A 0B 0C 14 15 16 1E 1F 20") + read[-2:]
    # The simulator's pipeline by hand: a * (pi/2, pi/3, pi/2), within 0.15 rad of the joint.
    joints = ticks_to_joints(start)
    expected = np.clip(action * dclaw.COMMAND_HALF_RANGE, joints - 0.15, joints + 0.15)
    ticks = joints_to_ticks(np.clip(expected, *limits))
    params = H("74 00 04 00") + b"".join(bytes([i]) + int(t).to_bytes(4, "little") for i, t in zip(DCLAW_IDS, ticks))
    assert write == dxl.packet(dxl.BROADCAST_ID, dxl.SYNC_WRITE, params)
    assert [servos.value(i, 116, 4) for i in DCLAW_IDS] == list(ticks)
    np.testing.assert_allclose(hand.read_joints(), joints, atol=1e-6)


def test_a_missing_servo_is_named_before_any_torque_is_on():
    servos = FakeServos({i: 2048 for i in DCLAW_IDS if i != 21})
    with pytest.raises(RobotError, match=r"servos \[21\] do not answer"):
        DClaw(dxl.Bus(servos, timeout=0.01), clock=ManualClock())
    assert {p[7] for p in servos.written} == {dxl.PING}


def test_an_unreachable_port_or_a_slow_bus_is_named():
    pytest.importorskip("dynamixel_sdk", reason="the serial port is opened by dynamixel-sdk (extra robot)")
    with pytest.raises(RobotError, match="/dev/no-such-dclaw"):
        open_dclaw("/dev/no-such-dclaw")
    with pytest.raises(RobotError, match="baud rate 9600"):
        check_baud(9600)
    check_baud(57600)


# --- camera ---------------------------------------------------------------------------------


def _video(path, frames, fps=10):
    cv2 = pytest.importorskip("cv2", reason="the camera reads through opencv-python-headless (extra robot)")
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (width, height))
    for rgb in frames:
        writer.write(np.ascontiguousarray(rgb[..., ::-1]))
    writer.release()
    return path


def test_camera_frames_are_centre_cropped_and_resized(tmp_path):
    from envs.robot.camera import OpenCVCamera

    # 96x64 frames, a colour each; the centre square is bordered by black bands that it must drop.
    colours = [(200, 40, 40), (40, 200, 40), (40, 40, 200)]
    frames = []
    for colour in colours:
        frame = np.zeros((64, 96, 3), np.uint8)
        frame[:, 16:80] = colour
        frames.append(frame)
    camera = OpenCVCamera(str(_video(tmp_path / "clip.avi", frames)), size=16)
    for colour in colours[1:]:  # opening read the first frame
        image = camera.grab()
        assert image.shape == (16, 16, 3) and image.dtype == np.uint8
        np.testing.assert_allclose(image.reshape(-1, 3).mean(0), colour, atol=12)
    assert camera.grab() is None  # the end of the file: a dropped frame
    camera.close()

    halves = np.zeros((64, 96, 3), np.uint8)
    halves[:, :48] = (220, 30, 30)
    camera = OpenCVCamera(str(_video(tmp_path / "halves.avi", [halves] * 2)), size=8, crop=(0, 0, 0.5, 1))
    np.testing.assert_allclose(camera.grab()[2:-2, 2:-2].reshape(-1, 3).mean(0), (220, 30, 30), atol=12)
    camera.close()


def test_an_unreachable_camera_is_named(tmp_path):
    pytest.importorskip("cv2", reason="the camera reads through opencv-python-headless (extra robot)")
    from envs.robot.camera import OpenCVCamera

    missing = str(tmp_path / "no_camera.avi")
    with pytest.raises(RobotError, match="no_camera.avi"):
        OpenCVCamera(missing, size=16)
    with pytest.raises(RobotError, match="crop"):
        OpenCVCamera(missing, size=16, crop=(0.5, 0, 0.2, 1))


# --- the twin and safety ---------------------------------------------------------------------


def _run(twin, actions):
    """Each action for one control step through the pipeline, on the twin's manual clock."""
    for action in actions:
        twin.send_targets(action_to_targets(action, twin.read_joints())[0])
        twin.clock.sleep_until(twin.clock.now() + 0.1)


ACTIONS = np.random.default_rng(0).uniform(-1, 1, (6, 9)).astype(np.float32)


def test_the_twin_without_faults_is_the_simulator(env):
    twin = Twin(env)
    _run(twin, ACTIONS)

    @jax.jit
    def simulate(key, actions):  # qpos alone: XLA computes none of the steps' pixels
        final = jax.lax.scan(lambda state, a: (env.step(state, a), None), env.reset(key), actions)[0]
        return final.physics.qpos

    qpos = simulate(jax.random.key(0), jnp.asarray(ACTIONS))
    np.testing.assert_allclose(twin.true_state()[0], qpos, atol=1e-5)
    np.testing.assert_array_equal(twin.grab_frame(), jax.jit(env.render)(qpos))


def test_latencies_delay_targets_and_observations(env):
    still, prompt, late = Twin(env), Twin(env), Twin(env, TwinConfig(action_latency=0.03))
    for twin in (prompt, late):
        twin.send_targets(dclaw.RESET_POSE + 0.15)
    for t in (0.01, 0.02, 0.03, 0.04):
        for twin in (still, prompt, late):
            twin.clock.sleep_until(t)
        assert not np.allclose(prompt.true_state()[0], still.true_state()[0])
        assert np.allclose(late.true_state()[0], still.true_state()[0]) == (t <= 0.03)

    seen = Twin(env, TwinConfig(observation_latency=0.02))
    truth = Twin(env)
    history = {}
    for k in range(1, 11):
        for twin in (seen, truth):
            twin.send_targets(dclaw.RESET_POSE - 0.1)
            twin.clock.sleep_until(k * 0.01)
        history[k] = truth.read_joints()
        if k > 2:
            np.testing.assert_array_equal(seen.read_joints(), history[k - 2])


def test_noise_and_drops_are_seeded_and_independent(env):
    def reads(config):
        twin = Twin(env, config)
        twin.clock.sleep_until(0.1)
        return np.stack([twin.read_joints() for _ in range(100)]), [twin.grab_frame() for _ in range(20)]

    clean_joints, clean_frames = reads(TwinConfig())
    noisy = TwinConfig(joint_noise=0.01, pixel_noise=5, brightness_jitter=0.2, colour_jitter=0.1, drop_rate=0.5, seed=3)
    joints, frames = reads(noisy)
    assert 0.008 < np.std(joints - clean_joints) < 0.012
    dropped = [f is None for f in frames]
    assert 3 < sum(dropped) < 17
    assert all(np.abs(f.astype(int) - clean_frames[0]).max() > 0 for f in frames if f is not None)
    again_joints, again_frames = reads(noisy)
    np.testing.assert_array_equal(joints, again_joints)
    assert all(np.array_equal(a, b) for a, b in zip(frames, again_frames) if a is not None)
    # Joint noise draws from its own stream: the frames are those of the clean twin.
    np.testing.assert_array_equal(reads(TwinConfig(joint_noise=0.05))[1][0], clean_frames[0])
    assert not np.array_equal(reads(TwinConfig(joint_noise=0.01, seed=4))[0], joints)


@pytest.mark.parametrize(
    "settings, named",
    [
        ({"action_latency": 0.025}, "action_latency=25 ms"),
        ({"observation_latency": -0.01}, "observation_latency"),
        ({"tick": 0.03}, "tick=30 ms"),
        ({"drop_rate": 1.0}, "drop_rate"),
    ],
)
def test_settings_the_clock_cannot_keep_are_named(settings, named):
    with pytest.raises(RobotError, match=named):
        TwinConfig(**settings)


def test_a_twin_without_images_has_no_camera():
    twin = make_twin("valve", image_size=None)
    assert isinstance(twin.clock, ManualClock) and twin.read_joints().shape == (9,)
    with pytest.raises(RobotError, match="no camera"):
        twin.grab_frame()


def test_a_speed_the_machine_cannot_keep_is_named(env):
    with pytest.raises(RobotError, match="twin speed 1e[+]06"):
        Twin(env, clock=WallClock(speed=1e6))
    with pytest.raises(RobotError, match="clock speed"):
        WallClock(speed=0)
    with pytest.raises(RobotError, match="deadline=50 ms"):
        SafetyConfig(deadline=0.05)


def test_targets_are_clipped_to_the_joint_ranges_and_the_step_limit(env):
    twin = Twin(env, TwinConfig(joint_noise=0.5))  # a glitching encoder
    safe = SafeRobot(twin, joint_limits(env.mj_model))
    sent = [safe.last_target]
    for _ in range(20):
        safe.act(np.ones(9, np.float32))
        sent.append(safe.last_target)
        twin.clock.sleep_until(twin.clock.now() + 0.1)
    sent = np.stack(sent)
    assert np.all(sent <= safe.high) and np.all(sent >= safe.low)
    assert np.abs(np.diff(sent, axis=0)).max() <= safe.config.max_step + 1e-6
    kinds = {(e.kind, e.cause.split()[0]) for e in safe.events}
    assert ("joint_range", "FFJ0") in kinds and any(kind == "step_limit" for kind, _ in kinds)
    # A clip is logged where it begins, not on every step it lasts.
    assert len(safe.events) == len({(e.kind, e.cause.split()[0], e.time) for e in safe.events})


def test_the_watchdog_holds_when_actions_stop(env):
    twin = Twin(env)
    safe = SafeRobot(twin, joint_limits(env.mj_model))
    safe.act(np.full(9, 0.5, np.float32))
    twin.clock.sleep_until(0.25)
    safe.check()
    assert not safe.holding
    twin.clock.sleep_until(0.35)
    safe.check()
    assert safe.holding and safe.events[-1].kind == "watchdog_hold" and "no action for 350 ms" in safe.events[-1].cause
    np.testing.assert_allclose(safe.last_target, np.clip(twin.read_joints(), safe.low, safe.high))
    safe.act(np.zeros(9, np.float32))
    assert not safe.holding
    with pytest.raises(ValueError, match=r"shape \(9,\)"):
        safe.act(np.zeros(3, np.float32))


def test_the_watchdog_thread_holds_on_the_wall_clock(env):
    twin = Twin(env, clock=WallClock(speed=2.0))
    safe = SafeRobot(twin, joint_limits(env.mj_model), SafetyConfig(deadline=0.2))
    done = safe.start_watchdog(poll=0.01)
    time.sleep(0.3)  # 0.6 s of robot time without an action
    done.set()
    assert safe.holding and safe.events[-1].kind == "watchdog_hold"


def test_a_stop_file_parks_the_hand_and_no_action_moves_it_again(env, tmp_path):
    twin = Twin(env)
    stop = tmp_path / "STOP"
    safe = SafeRobot(twin, joint_limits(env.mj_model), SafetyConfig(stop_file=str(stop)))
    for k in range(10):
        safe.act(np.ones(9, np.float32))
        twin.clock.sleep_until(0.1 * (k + 1))
    assert np.abs(twin.read_joints() - dclaw.RESET_POSE).max() > 0.5
    stop.touch()
    with pytest.raises(RobotStopped, match="stop file"):
        safe.act(np.ones(9, np.float32))
    assert [e.kind for e in safe.events[-2:]] == ["stop", "parked"]
    parked = twin.true_state()[0][:9]
    assert np.abs(parked - dclaw.RESET_POSE).max() <= safe.config.park_tolerance
    with pytest.raises(RobotStopped):
        safe.act(-np.ones(9, np.float32))
    twin.clock.sleep_until(twin.clock.now() + 1.0)
    np.testing.assert_allclose(twin.true_state()[0][:9], parked, atol=0.02)


def test_a_signal_parks_the_hand(env):
    twin = Twin(env)
    safe = SafeRobot(twin, joint_limits(env.mj_model))
    previous = stop_on_signals(safe, (signal.SIGUSR1,))
    try:
        os.kill(os.getpid(), signal.SIGUSR1)
        safe.check()
    finally:
        signal.signal(signal.SIGUSR1, previous[signal.SIGUSR1])
    assert safe.stopped and safe.events[0].cause == "signal SIGUSR1"


def test_the_period_statistics_of_known_steps():
    # Every 100 ms, but the fourth step starts 20 ms late and the fifth on time again.
    starts, work = [0.0, 0.1, 0.2, 0.32, 0.4, 0.5], [0.01, 0.01, 0.03, 0.01, 0.01, 0.02]
    stats = period_statistics(starts, work, target=0.1)
    assert stats["steps"] == 5 and stats["target_period_ms"] == pytest.approx(100)
    deviation = stats["period_deviation_ms"]
    assert deviation["median"] == pytest.approx(0, abs=1e-9)
    assert deviation["p99"] == pytest.approx(20) and deviation["max"] == pytest.approx(20)
    assert stats["late_steps"] == 1  # the 80 ms period after it is early, not late
    assert stats["period_ms"]["max"] == pytest.approx(120) and stats["step_work_ms"]["median"] == pytest.approx(10)
    assert "p99 20.00 ms" in period_summary(stats) and "1 late" in period_summary(stats)
    unpaced = period_statistics(starts, work, target=None)
    assert "period_deviation_ms" not in unpaced and unpaced["period_ms"]["median"] == pytest.approx(100)
    assert period_statistics([0.0], [], target=0.1)["period_deviation_ms"] is None
    assert wall_period(WallClock(speed=2.0)) == pytest.approx(0.05) and wall_period(ManualClock()) is None


def test_step_times_grow_and_leave_out_an_unfinished_step():
    times = StepTimes(capacity=2)
    for k in range(5):
        times.start(0.1 * k)
        if k < 4:
            times.worked(0.1 * k + 0.01)
    stats = times.statistics(target=0.1)
    assert stats["steps"] == 4 and stats["late_steps"] == 0
    assert stats["step_work_ms"]["max"] == pytest.approx(10)
