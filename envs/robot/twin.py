"""A digital twin of the D'Claw: the task's simulator behind the `Robot` protocol, on a clock.

The twin runs the task's own model and C engine (`envs.load(task, physics="c")`) in ticks of
`TwinConfig.tick` (10 ms: four of the model's 2.5 ms timesteps), so that a target sent between
control steps, or late, takes effect when it would on the hardware. Time is the clock's: a
`WallClock(speed)` paces the twin at 10 Hz x speed of wall-clock time, and every call first
simulates the ticks that have elapsed; a `ManualClock` leaves it unpaced for tests, moving only
when the caller waits. Targets go to the servos directly, as on the hardware: the normalized
action's pipeline runs on the actor's side (`envs.robot.protocol.action_to_targets`).

What the twin injects, each from its own seeded stream so that turning one on changes no other:
action latency (a target takes effect that much later), observation latency (joints and frames
show the state of that much earlier), joint encoder noise, camera pixel noise, brightness and
colour jitter per frame, and dropped frames.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
import time

import jax
import numpy as np

import envs
from envs import dclaw, physics
from envs.env import Env
from envs.robot.protocol import PERIOD, Clock, ManualClock, RobotError, WallClock

# Of a wall-clock control period, the share the twin may spend simulating and rendering: the rest
# is the actor's (its policy, its safety checks) and slack for the scheduler.
RATE_BUDGET = 0.5
STREAMS = ("joints", "pixels", "jitter", "drops")


@dataclasses.dataclass(frozen=True)
class TwinConfig:
    """Latencies in seconds (whole ticks), joint noise in radians (standard deviation), pixel noise
    in 0..255 levels (standard deviation), brightness and colour jitter as the largest relative
    change of a frame's brightness and of each colour channel's gain, drop_rate as the chance that
    a frame is dropped."""

    action_latency: float = 0.0
    observation_latency: float = 0.0
    joint_noise: float = 0.0
    pixel_noise: float = 0.0
    brightness_jitter: float = 0.0
    colour_jitter: float = 0.0
    drop_rate: float = 0.0
    seed: int = 0
    tick: float = 0.01

    def __post_init__(self):
        for name in ("joint_noise", "pixel_noise"):
            _check_range(name, getattr(self, name), 0.0, math.inf)
        for name in ("brightness_jitter", "colour_jitter", "drop_rate"):
            _check_range(name, getattr(self, name), 0.0, 1.0)
        divides("tick", self.tick, PERIOD, "the control period")
        ticks_in("action_latency", self.action_latency, self.tick)
        ticks_in("observation_latency", self.observation_latency, self.tick)


def _check_range(name: str, value: float, low: float, high: float) -> None:
    if not (low <= value < high):
        raise RobotError(f"twin setting {name} must lie in [{low}, {high}), got {value}")


def whole_multiple(duration: float, unit: float) -> int | None:
    """How many `unit`s make `duration`, or None where that is not a whole number >= 0."""
    if not (math.isfinite(duration) and duration >= 0 and unit > 0):
        return None
    count = round(duration / unit)
    return count if abs(count * unit - duration) < 1e-9 else None


def ticks_in(name: str, duration: float, tick: float) -> int:
    """How many ticks the latency `name` lasts; one the clock cannot keep raises, naming it."""
    count = whole_multiple(duration, tick)
    if count is None:
        raise RobotError(
            f"twin setting {name}={duration * 1000:g} ms: the twin keeps latencies in whole {tick * 1000:g} ms ticks"
        )
    return count


def divides(name: str, part: float, whole: float, what: str) -> int:
    """How many `part`s make `whole`, which must be a whole number >= 1."""
    count = whole_multiple(whole, part) if part > 0 else None
    if not count:
        raise RobotError(f"twin setting {name}={part * 1000:g} ms must divide {what} ({whole * 1000:g} ms)")
    return count


def perturb_frame(
    image: np.ndarray, config: TwinConfig, rng_pixels: np.random.Generator, rng_jitter: np.random.Generator
) -> np.ndarray:
    """`image` as a camera would deliver it: a brightness and per-channel gain drawn for the frame,
    then independent pixel noise."""
    gain = rng_jitter.uniform(1 - config.brightness_jitter, 1 + config.brightness_jitter)
    gain = gain * rng_jitter.uniform(1 - config.colour_jitter, 1 + config.colour_jitter, size=3)
    noisy = image.astype(np.float32) * gain + rng_pixels.normal(0.0, config.pixel_noise, image.shape)
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)


def check_rate(period_cost: float, speed: float, task: str) -> None:
    """Refuse a speed whose control period the twin cannot keep on this machine."""
    wall_period = PERIOD / speed
    if period_cost > RATE_BUDGET * wall_period:
        fastest = RATE_BUDGET * PERIOD / period_cost
        raise RobotError(
            f"twin speed {speed:g}: a control period would last {wall_period * 1000:.3g} ms of wall time, but one "
            f"period of the {task} twin takes {period_cost * 1000:.3g} ms to simulate and render here; "
            f"speeds up to {fastest:.3g} fit"
        )


@functools.cache
def _programs(env: Env, substeps: int):
    """The twin's compiled tick, renderer and start state of `env`: compiled once per env, however
    many twins share it."""
    # One host thread: a single hand gains nothing from a pool, and the machine is shared.
    step = jax.jit(physics.make_c_physics(env.mj_model, substeps, num_threads=1).step)
    render = jax.jit(env.render) if env.config.image_size is not None else None

    @jax.jit
    def start(key):
        state = env.reset(key).physics
        return state.qpos, state.qvel

    return step, render, start


class Twin:
    """The `Robot` protocol on the simulated task `env` (a C-engine env from `envs.load`)."""

    def __init__(self, env: Env, config: TwinConfig = TwinConfig(), clock: Clock | None = None):
        self.env, self.config = env, config
        self.clock = clock if clock is not None else ManualClock()
        model = env.mj_model
        substeps = whole_multiple(config.tick, model.opt.timestep)
        if not substeps:
            raise RobotError(
                f"twin setting tick={config.tick * 1000:g} ms is not a whole number of the model's "
                f"{model.opt.timestep * 1000:g} ms timesteps"
            )
        self.ticks_per_period = divides("tick", config.tick, PERIOD, "the control period")
        observation_delay = ticks_in("observation_latency", config.observation_latency, config.tick)
        self._step, self._render, start = _programs(env, substeps)
        self.rngs = dict(zip(STREAMS, map(np.random.default_rng, np.random.SeedSequence(config.seed).spawn(4))))
        self.qpos, self.qvel = (np.asarray(x) for x in start(jax.random.key(config.seed)))
        self.ctrl = self.qpos[: dclaw.NUM_JOINTS].copy()  # the servos hold the start pose
        speed = getattr(self.clock, "speed", None)
        if speed is not None:
            check_rate(self._period_cost(), speed, env.name)
        # The twin starts now: the time its compilation took is not simulated.
        self.ticks = self._now_tick()
        self._pending: collections.deque[tuple[int, np.ndarray]] = collections.deque()
        self._history = collections.deque([(self.ticks, self.qpos)], maxlen=observation_delay + 2)

    def _period_cost(self) -> float:
        """Wall seconds to simulate one control period and render a frame, compiled, best of three;
        the twin's own state is left as it was."""
        qpos, qvel = self.qpos, self.qvel
        self._render_qpos(qpos)
        self._step(qpos, qvel, self.ctrl)
        costs = []
        for _ in range(3):
            start = time.perf_counter()
            for _ in range(self.ticks_per_period):
                qpos, qvel = jax.block_until_ready(self._step(qpos, qvel, self.ctrl))
            self._render_qpos(qpos)
            costs.append(time.perf_counter() - start)
        return min(costs)

    def _render_qpos(self, qpos: np.ndarray) -> np.ndarray | None:
        return None if self._render is None else np.asarray(self._render(qpos))

    def _now_tick(self, delay: float = 0.0) -> int:
        return math.floor((self.clock.now() - delay) / self.config.tick + 1e-9)

    def _advance(self) -> None:
        """Simulate every tick that has begun and ended by now, each under the targets in effect."""
        for _ in range(self._now_tick() - self.ticks):
            while self._pending and self._pending[0][0] <= self.ticks:
                self.ctrl = self._pending.popleft()[1]
            qpos, qvel = self._step(self.qpos, self.qvel, self.ctrl)
            self.qpos, self.qvel = np.asarray(qpos), np.asarray(qvel)
            self.ticks += 1
            self._history.append((self.ticks, self.qpos))

    def _observed_qpos(self) -> np.ndarray:
        """The state that observations show now: the one observation-latency ago."""
        self._advance()
        seen = self._now_tick(self.config.observation_latency)
        return next((q for t, q in reversed(self._history) if t <= seen), self._history[0][1])

    def read_joints(self) -> np.ndarray:
        joints = self._observed_qpos()[: dclaw.NUM_JOINTS]
        noise = self.rngs["joints"].normal(0.0, self.config.joint_noise, joints.shape)
        return (joints + noise).astype(np.float32)

    def send_targets(self, targets: np.ndarray) -> None:
        self._advance()
        effect = math.ceil((self.clock.now() + self.config.action_latency) / self.config.tick - 1e-9)
        self._pending.append((effect, np.asarray(targets, np.float32).copy()))

    def grab_frame(self) -> np.ndarray | None:
        if self._render is None:
            raise RobotError(f"the {self.env.name} twin has no camera: it was loaded with image_size=None")
        qpos = self._observed_qpos()
        if self.rngs["drops"].random() < self.config.drop_rate:
            return None
        return perturb_frame(self._render_qpos(qpos), self.config, self.rngs["pixels"], self.rngs["jitter"])

    def true_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(qpos, qvel) now, without latency or noise: what only a simulator knows (for evaluation)."""
        self._advance()
        return self.qpos, self.qvel

    def close(self) -> None:
        self._pending.clear()


def make_twin(task: str, config: TwinConfig = TwinConfig(), speed: float | None = None, **env_overrides) -> Twin:
    """The twin of `task` on the C engine, paced at `speed` times real time (`WallClock`), or
    unpaced for None (`ManualClock`); `env_overrides` go to `envs.load` (image_size, ...)."""
    clock = ManualClock() if speed is None else WallClock(speed)
    return Twin(envs.load(task, physics="c", num_threads=1, **env_overrides), config, clock)
