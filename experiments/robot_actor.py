"""The actor of the actor/learner split: owns the robot, behind `SafeRobot`, and keeps its clock.

Each control step (`PERIOD`, 10 Hz of the robot's clock) it observes what the robot has on board
(the camera frame, the joint angles, the last action sent), samples an action from the policy
whose turn it is (`robot_learner.acting_policy`: the same alternation as the learner's; SAC's
stochastic action, deterministic=False, as in training), sends it through the safety layer, waits
for the next step's start and streams the numbered transition (`transport.transition_message`).

It acts with the newest parameters that have arrived and never waits for the learner once it has
had one message: if the learner stalls or dies, it goes on with its last policy, keeping its
transitions in the bounded outbox, and re-sends them when a learner says it lacks them; those it no
longer holds (it started after them, or its outbox overflowed) it tells the learner are lost
(`transport.Lost`), with a warning of its own. Before the first message it has no policy, and the
hand stays held by the safety layer's watchdog. Its first transition is numbered after the last one
the learner holds, so a restarted actor goes on where the learner is. A dropped camera frame is
replaced by the last frame that arrived.

It records its own clock from the first step it acts on (`envs.robot.timing`): each step's start
and work, as wall time, two floats a step. Their statistics go to `ActorSettings.period_file`
every `report_every` steps, in the slack of a step after its action is sent, so that a killed
actor leaves those up to its last minute; `experiments.robot` writes them again when it stops.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from envs import dclaw
from envs.robot import Robot, SafeRobot
from envs.robot.protocol import PERIOD, action_to_targets
from envs.robot.timing import StepTimes, thread_scheduling, wall_period
from experiments.robot_learner import Parts, acting_policy
from r3l_jax import iteration as it
from r3l_jax import sac, transport, vae

logger = logging.getLogger("r3l_jax")


def observe(robot: Robot, last_action: np.ndarray, last_frame: np.ndarray) -> dict:
    """What the robot has on board now: frame (the last one where the camera dropped it), joints, action."""
    frame = robot.grab_frame()
    return {
        "pixels": last_frame if frame is None else frame,
        "claw_qpos": np.asarray(robot.read_joints(), np.float32),
        "last_action": np.asarray(last_action, np.float32),
    }


def blank_observation(image_size: int) -> dict:
    """An observation of nothing: a black frame, zero joints, zero last action."""
    zeros = np.zeros(dclaw.NUM_JOINTS, np.float32)
    return {"pixels": np.zeros((image_size, image_size, 3), np.uint8), "claw_qpos": zeros, "last_action": zeros}


def asks_resend(previous: transport.LearnerStatus | None, status: transport.LearnerStatus) -> bool:
    """Whether `status` asks for the transitions after `status.held` again: it is the first heard, a
    new learner's (which lost what was queued to the last one), or a new re-send request."""
    return previous is None or (status.incarnation, status.resends) != (previous.incarnation, previous.resends)


def parameter_templates(parts: Parts, agent: sac.SACState) -> dict:
    """The structure the learner's parameter messages restore into; `agent` is any SAC state."""
    key = jax.random.key(0)
    policies = {
        name: {"actor_params": agent.actor_params, "critic_params": agent.critic_params} for name in parts.roles
    }
    uses_vae = parts.networks.vae is not None
    return {"policies": policies, "vae": vae.init(parts.networks.vae, key) if uses_vae else None}


def make_act(parts: Parts):
    """`act(agent, vae_state, obs, key) -> action (9,)`, jitted: the learners' view of `obs`, then SAC."""
    c, networks = parts.config.iteration, parts.networks

    @jax.jit
    def act(agent: sac.SACState, vae_state, obs: dict, key: jax.Array) -> jax.Array:
        batch = jax.tree.map(lambda x: jnp.asarray(x)[None], obs)
        seen = it.learner_observation(c, networks, batch, vae_state)
        return sac.act(networks.sac, agent, seen, key, deterministic=False)[0]

    return act


@dataclasses.dataclass(frozen=True)
class ActorSettings:
    outbox: int = 36_000  # transitions kept for re-sending: an hour at 10 Hz
    seed: int = 0
    period_file: Path | None = None  # where the control period's statistics go (None: nowhere)
    report_every: int = 600  # control steps between writes of period_file: a minute at 10 Hz


def write_period_report(path: Path, report: dict) -> None:
    """`report` as JSON at `path`, through a rename, so a reader never sees half of it."""
    partial = path.with_name(path.name + ".partial")
    partial.write_text(json.dumps(report, indent=2) + "\n")
    os.replace(partial, path)


class Actor:
    """One control step per `step()`, paced by the robot's clock from the first policy on."""

    def __init__(
        self, parts: Parts, hand: SafeRobot, link: transport.ActorLink, settings: ActorSettings = ActorSettings()
    ):
        self.parts, self.hand, self.robot, self.link = parts, hand, hand.robot, link
        # What the messages leave out (target critics, optimizer states) `sac.act` never reads.
        self.agent_template = sac.init(parts.networks.sac, parts.learner, jax.random.key(0))
        self.templates = parameter_templates(parts, self.agent_template)
        self.act = make_act(parts)
        self.settings = settings
        self.times = StepTimes()
        self._compile(settings.seed)
        self.outbox = transport.Outbox(settings.outbox)
        self.key = jax.random.key(settings.seed)
        self.policies: dict | None = None
        self.status: transport.LearnerStatus | None = None
        self.seq = 0
        self.steps = 0  # control steps taken by this actor
        self.obs: dict | None = None
        self.next_time = 0.0

    def _compile(self, seed: int) -> None:
        """Run the action's programs once on the templates, so the first step the clock times does
        not compile them."""
        obs = blank_observation(self.parts.config.iteration.image_size)
        jax.block_until_ready(self.act(self.agent_template, self.templates["vae"], obs, jax.random.key(seed)))
        action_to_targets(obs["last_action"], obs["claw_qpos"])

    def period_report(self) -> dict:
        """The control period kept so far (`envs.robot.timing.period_statistics`), the scheduling
        of the thread that keeps it (this one's), and the safety layer's events."""
        kinds = collections.Counter(event.kind for event in self.hand.events)
        return {
            **self.times.statistics(wall_period(self.robot.clock)),
            "control_thread": thread_scheduling(),
            "safety_events": sum(kinds.values()),
            "safety_events_by_kind": dict(sorted(kinds.items())),
        }

    def receive(self) -> None:
        """Take the newest parameter message, if one came, and act on what it says of the learner."""
        message = self.link.latest()
        if message is None:
            return
        status, parameters = message
        restored = serialization.from_state_dict(self.templates, parameters)
        self.policies = {
            "agents": {name: self.agent_template.replace(**p) for name, p in restored["policies"].items()},
            "vae": restored["vae"],
        }
        previous, self.status = self.status, status
        if previous is None and not self.outbox.messages:
            self.seq = status.held + 1  # a (re)started actor numbers on from the learner
            self.outbox.rewind(self.seq)
        elif asks_resend(previous, status):
            logger.info("actor: the learner holds transitions up to %d; re-sending from there", status.held)
            lost = self.outbox.rewind(status.held + 1)
            if lost is not None:
                logger.warning(
                    "actor: transitions %d..%d (%d) are lost: this actor no longer holds them (it started after "
                    "them, or its outbox of %d dropped %d so far); telling the learner",
                    lost.first,
                    lost.last,
                    lost.count,
                    self.outbox.size,
                    self.outbox.dropped,
                )
        self.outbox.forget_through(status.saved)

    def step(self) -> bool:
        """One control step, or, before the first policy has arrived, a check for it; whether it acted."""
        self.receive()
        if self.policies is None:
            return False
        clock = self.robot.clock
        if self.obs is None:
            # Its frame is seen only if the very first frame is dropped.
            blank = blank_observation(self.parts.config.iteration.image_size)
            self.obs = observe(self.robot, blank["last_action"], blank["pixels"])
            # The clock starts after the first observation, which on the twin first simulates
            # the time the actor waited for a policy.
            self.next_time = clock.now()
            self.times.start(time.perf_counter())
        name = acting_policy(self.parts, self.seq)
        action = self.act(
            self.policies["agents"][name], self.policies["vae"], self.obs, jax.random.fold_in(self.key, self.seq)
        )
        last_action = self.hand.act(np.asarray(action))
        # A late step delays the steps after it rather than shortening them.
        self.next_time = max(self.next_time + PERIOD, clock.now())
        self.times.worked(time.perf_counter())
        if self.settings.period_file is not None and (self.steps + 1) % self.settings.report_every == 0:
            write_period_report(self.settings.period_file, self.period_report())
        clock.sleep_until(self.next_time)
        self.times.start(time.perf_counter())
        next_obs = observe(self.robot, last_action, self.obs["pixels"])
        self.outbox.add(self.seq, transport.transition_message(self.seq, self.obs, action, next_obs))
        self.outbox.flush(self.link.send)
        self.obs, self.seq, self.steps = next_obs, self.seq + 1, self.steps + 1
        return True
