"""A robot behind one small protocol: the D'Claw on its Dynamixel servos, or its digital twin.

    twin = envs.robot.make_twin("valve", TwinConfig(action_latency=0.03), speed=3)
    hand = SafeRobot(twin, joint_limits(twin.env.mj_model), SafetyConfig(stop_file="STOP"))
    last_action = hand.act(action)          # one 10 Hz control step, through the safety layer
    hand.robot.read_joints(), hand.robot.grab_frame()

On hardware, `open_dclaw("/dev/ttyUSB0", camera=OpenCVCamera(0, 32))` takes the twin's place
(with the optional extra `robot`).
"""

from envs.robot.camera import OpenCVCamera
from envs.robot.dclaw_driver import DClaw, open_dclaw
from envs.robot.protocol import ManualClock, Robot, RobotError, WallClock, action_to_targets, hold, joint_limits
from envs.robot.safety import RobotStopped, SafeRobot, SafetyConfig, SafetyEvent, stop_on_signals
from envs.robot.twin import Twin, TwinConfig, make_twin

__all__ = [
    "DClaw",
    "ManualClock",
    "OpenCVCamera",
    "Robot",
    "RobotError",
    "RobotStopped",
    "SafeRobot",
    "SafetyConfig",
    "SafetyEvent",
    "Twin",
    "TwinConfig",
    "WallClock",
    "action_to_targets",
    "hold",
    "joint_limits",
    "make_twin",
    "open_dclaw",
    "stop_on_signals",
]
