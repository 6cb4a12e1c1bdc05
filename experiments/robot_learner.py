"""The learner of the actor/learner split: the replay and the updates, fed by a robot's actor.

It runs the simulated iteration's own pieces, one received transition at a time: the observation
the learners see (`iteration.learner_observation`: the frozen VAE's latent), the train state
(`train_state.make_train_state`), each policy's update (`train_state.make_policy_update`) and the
classifiers' step (`iteration.classifiers_step`). The turn structure is Algorithm 1's: the policy
acting on transition `seq` is the method's policy number (seq // H) mod (number of policies), so
R3L's task policy and perturbation controller alternate every H steps, as in simulation. Each
accepted transition is followed by K = `updates_per_step` updates of the policy that took it (none
until the replay holds a turn, as in simulation); a turn's H transitions enter the replay when it
ends, and then n_VICE classifier steps follow.

Transitions are accepted strictly in sequence (`Intake`): one numbered `held + 1` enters, an older
one is a duplicate and a newer one a gap, both dropped and counted, and a gap asks the actor to
re-send (`transport.LearnerStatus`). The state, replay and turn in progress included, is
checkpointed with `r3l_jax.checkpoint` every `checkpoint_every` transitions and on SIGTERM/SIGINT,
and a learner started on the same run directory resumes from it; the transitions it had held past
that checkpoint come again from the actor's outbox, so none is lost or counted twice.

Some cannot come again. An actor that dies after a checkpoint takes with it the transitions the
learner had past it; if the learner then dies too before its next checkpoint, the new actor (which
numbered on from what the learner held then) never had them. And an actor whose bounded outbox
overflowed has dropped the oldest ones, which a learner away that long may still lack. The actor
then says which are lost (`transport.Lost`), and the learner stops: one error naming the range,
exit status 2, its state checkpointed as it holds it, so nothing it took is lost and nothing waits
for good. It does not skip the range and go on, because its replay takes only whole turns of H
steps in sequence (`r3l_jax.replay`: a step's next observation is the next slot of its turn's
segment, filled at slot `seq % H`, and n-step returns, where used, read the slots after it). A range that begins
or ends inside a turn leaves a hole in that turn: entering the turn would make up transitions
between observations that do not follow each other, and leaving it out would drop transitions the
learner took or the actor still holds. The learner started again beside a new actor goes on from
what it holds: the new actor numbers on from there, as any new actor does, and what the old one
still held is given up.

On a twin, the task policy is also evaluated in the task's simulator every `eval_every` accepted
transitions, at 0 and at the end (`make_task_evaluation`: a simulated run's own evaluation), into
the run directory's `metrics.jsonl` / `metrics.csv` as `experiments.train` logs its evaluations,
with step = transitions held, so the two curves compare directly. A resumed learner's log is cut
back to its checkpoint, so a learner killed and started again logs each evaluation once.

Differences from the simulated iteration: the robot has no resets and no true reward, so only
reset-free methods with a learned reward run (`check_method`); the replay also keeps each
transition's sequence number (`seq`, which no update reads), so a replay can be checked against
the actor's numbering; and the updates of a step run after its transition arrives, where in
simulation they overlap the step.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization, struct

from envs import dclaw
from experiments import train as sim_train
from experiments.profiles import RESUMABLE_CHANGES, RunConfig
from r3l_jax import checkpoint, counters, policies, transport, vae, vice
from r3l_jax import iteration as it
from r3l_jax import train_state as ts
from r3l_jax.config import Config
from r3l_jax.replay import Replay, make_replay

logger = logging.getLogger("r3l_jax")


class LearnerError(RuntimeError):
    """A learner that cannot start or go on; the message says why."""


@struct.dataclass
class LearnerState:
    """What a learner checkpoint holds: the train state and the turn being received."""

    train: ts.TrainState
    segment: it.Segment  # observations [H + 1, 1, ...], transitions [H, 1, ...]
    held: jax.Array  # the last sequence number accepted, -1 for none


@dataclasses.dataclass(frozen=True)
class LearnerSettings:
    checkpoint_every: int = 500  # accepted transitions between checkpoints (50 s at 10 Hz)
    publish_every: float = 0.5  # wall seconds between parameter messages
    keep_checkpoints: int = 2
    # Accepted transitions between evaluations of the task policy in the task's simulator (and one
    # at 0 and at the end); None for none, as on a real robot, which has no simulator of its scene.
    eval_every: int | None = None

    def __post_init__(self):
        if self.checkpoint_every < 1 or not self.publish_every > 0:
            raise LearnerError("checkpoint_every must be >= 1 and publish_every positive")
        if self.eval_every is not None and self.eval_every < 1:
            raise LearnerError("eval_every must be >= 1, or None for no evaluation")


def check_method(config: it.IterationConfig) -> None:
    """Refuse a method the robot cannot run: it needs pixels, no resets and no true reward."""
    method = config.method_spec
    if method.observation != "pixels" or method.resets != "none":
        raise LearnerError(f"{method.name} needs {method.observation} observations or resets, which a robot lacks")
    if any(policy.extrinsic == "true" for policy in config.policies):
        raise LearnerError(f"{method.name} learns from the true reward, which a robot does not know")
    if config.num_envs != 1 or config.handover_finger_reset:
        raise LearnerError("a robot is one env, with no handover finger reset")


def onboard_spec(image_size: int) -> dict:
    """One step's on-board observation, as the actor sends it and the env observes it."""
    return {
        "pixels": jax.ShapeDtypeStruct((image_size, image_size, 3), jnp.uint8),
        "claw_qpos": jax.ShapeDtypeStruct((dclaw.NUM_JOINTS,), jnp.float32),
        "last_action": jax.ShapeDtypeStruct((dclaw.NUM_JOINTS,), jnp.float32),
    }


def transition_spec() -> dict:
    return {
        "action": jax.ShapeDtypeStruct((dclaw.NUM_JOINTS,), jnp.float32),
        "seq": jax.ShapeDtypeStruct((), jnp.int32),
    }


@dataclasses.dataclass(frozen=True, eq=False)
class Parts:
    """The static pieces both ends build from one run config: networks, learner sizes, replay."""

    config: RunConfig
    learner: Config
    networks: ts.Networks
    replay: Replay
    roles: tuple[str, ...]


def make_parts(config: RunConfig) -> Parts:
    c = config.iteration
    check_method(c)
    learner = it.learner_config(c, state_dim=0)  # a pixel method: no state observation
    method = c.method_spec
    networks = ts.make_networks(
        learner, with_vice=method.uses_vice, with_rnd=method.uses_rnd, with_vae=method.encoder == "vae"
    )
    example_vae = jax.eval_shape(vae.init, networks.vae, jax.random.key(0)) if method.encoder == "vae" else None
    one = jax.eval_shape(
        lambda raw, vae_state: it.learner_observation(c, networks, raw, vae_state),
        jax.tree.map(lambda s: jax.ShapeDtypeStruct((1,) + s.shape, s.dtype), onboard_spec(c.image_size)),
        example_vae,
    )
    replay = make_replay(
        jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape[1:], s.dtype), one),
        transition_spec(),
        capacity=c.replay_capacity,
        segment_length=c.turn_length,
        num_envs=1,
        num_seeds=1 if c.shared_replay or method.second is None else 2,
    )
    roles = tuple(policy.name for policy in c.policies)
    return Parts(config, learner, networks, replay, roles)


def turn_of(parts: Parts, seq: int) -> int:
    """Which turn of its cycle transition `seq` falls in: the turns of H steps alternate, as in Algorithm 1."""
    return (seq // parts.config.iteration.turn_length) % len(parts.roles)


def acting_policy(parts: Parts, seq: int) -> str:
    """Which policy acts on transition `seq`."""
    return parts.roles[turn_of(parts, seq)]


def init_state(parts: Parts, key: jax.Array, vae_state) -> LearnerState:
    c = parts.config.iteration
    train = ts.make_train_state(
        parts.networks,
        parts.learner,
        parts.replay,
        key,
        policies=c.policies,
        vae_state=vae_state,
        shared_replay=c.shared_replay,
    )
    H = c.turn_length
    observations = jax.tree.map(lambda s: jnp.zeros((H + 1, 1) + s.shape, s.dtype), parts.replay.observation_spec)
    transitions = jax.tree.map(lambda s: jnp.zeros((H, 1) + s.shape, s.dtype), parts.replay.transition_spec)
    return LearnerState(train, it.Segment(observations, transitions), jnp.int32(-1))


def policy_parameters(state: LearnerState, roles: tuple[str, ...]) -> dict:
    """What the actor needs to act, as host arrays: each policy's actor and critic parameters (the
    critic holds the encoder `sac.act` reads) and the frozen VAE."""
    policies = {
        name: {
            "actor_params": getattr(state.train, name).sac.actor_params,
            "critic_params": getattr(state.train, name).sac.critic_params,
        }
        for name in roles
    }
    return serialization.to_state_dict(jax.device_get({"policies": policies, "vae": state.train.vae}))


def accept(held: int, seq: int) -> str:
    """What to do with transition `seq` when `held` is the last one taken: take, duplicate or gap."""
    return "take" if seq == held + 1 else "duplicate" if seq <= held else "gap"


def lost_next(held: int, lost: transport.Lost) -> bool:
    """Whether `lost` names the next transition the learner lacks, `held` + 1, which then can never
    come. One naming others was said to an earlier learner, one restarted since: it hears of its own."""
    return lost.first <= held + 1 <= lost.last


def lost_error(held: int, lost: transport.Lost) -> str:
    return (
        f"transitions {held + 1}..{lost.last} ({lost.last - held}) are lost: the actor no longer holds them "
        f"(it started after them, or its outbox overflowed), and the replay takes only whole turns in "
        f"sequence; stopping with transitions 0..{held} checkpointed. To go on from {held + 1}, start the "
        f"learner again beside a new actor, which numbers on from what the learner holds"
    )


@dataclasses.dataclass
class Intake:
    """The learner's end of the sequence protocol, apart from the learning: which arriving message is
    the next transition, which are dropped and counted, when to ask the actor to re-send, and a loss
    that ends the run (see the module docstring)."""

    held: int  # the last sequence number taken, -1 for none; its taker sets it
    saved: int  # the last one in the newest checkpoint
    incarnation: str = dataclasses.field(default_factory=lambda: uuid.uuid4().hex)
    resends: int = 0
    duplicates: int = 0
    gaps: int = 0
    waiting: bool = False  # a re-send asked and its first transition not yet come

    @property
    def status(self) -> transport.LearnerStatus:
        return transport.LearnerStatus(self.held, self.saved, self.incarnation, self.resends)

    def sort(self, message: dict) -> str:
        """What to do with `message`: "take" it (the next transition), "drop" it, or "ask" (publish
        the status: a re-send request). Raises LearnerError for the actor's word that the next
        transition is lost."""
        if "lost" in message:
            lost = transport.Lost(**message["lost"])
            if lost_next(self.held, lost):
                raise LearnerError(lost_error(self.held, lost))
            return "drop"
        seq = int(message["seq"])
        verdict = accept(self.held, seq)
        if verdict == "take":
            self.waiting = False
            return "take"
        if verdict == "duplicate":
            self.duplicates += 1
            return "drop"
        self.gaps += 1
        if self.waiting:  # one re-send request per gap, however many follow it in flight
            return "drop"
        self.resends, self.waiting = self.resends + 1, True
        logger.info("learner: transition %d after %d; asking for a re-send", seq, self.held)
        return "ask"


@dataclasses.dataclass(frozen=True, eq=False)
class Programs:
    """The learner's jitted steps over a `LearnerState`."""

    record: object  # (state, obs, action, seq, step) -> state: the step into the turn in progress
    end_turn: dict  # name -> (state, next_obs) -> state: the turn completed enters the replay
    update: dict  # name -> state -> (state, metrics): K updates of that policy
    classifiers: object  # (state, goals) -> (state, metrics): one step of every classifier


def make_programs(parts: Parts) -> Programs:
    c, networks, replay = parts.config.iteration, parts.networks, parts.replay
    K = c.updates_per_step
    policy_updates = {
        policy.name: ts.make_policy_update(networks, parts.learner, replay, policy) for policy in c.policies
    }
    vice_update = None if networks.vice is None else vice.make_update(networks.vice, parts.learner)

    def seen(state: LearnerState, raw: dict) -> dict:
        batch = jax.tree.map(lambda x: jnp.asarray(x)[None], raw)
        return it.learner_observation(c, networks, batch, state.train.vae)

    def record(state: LearnerState, raw: dict, action: jax.Array, seq: jax.Array, step: jax.Array) -> LearnerState:
        segment = state.segment
        item = {"action": action[None], "seq": seq[None]}
        segment = it.Segment(
            jax.tree.map(lambda b, x: b.at[step].set(x), segment.observations, seen(state, raw)),
            jax.tree.map(lambda b, x: b.at[step].set(x), segment.transitions, item),
        )
        train = state.train.replace(env_steps=counters.add(state.train.env_steps, 1))
        return state.replace(train=train, segment=segment, held=seq)

    def end_turn(state: LearnerState, next_raw: dict, name: str) -> LearnerState:
        observations = jax.tree.map(lambda b, x: b.at[-1].set(x), state.segment.observations, seen(state, next_raw))
        owner = it.replay_owner(state.train, name)
        policy = getattr(state.train, owner)
        policy = policy.replace(replay=replay.add(policy.replay, observations, state.segment.transitions))
        return state.replace(train=state.train.replace(**{owner: policy}))

    def update(state: LearnerState, name: str) -> tuple[LearnerState, dict]:
        train = state.train
        key, key_update = jax.random.split(train.key)
        buffer, policy = it.replay_of(train, name), getattr(train, name)

        def one(learners, step_key):
            return policy_updates[name](learners, step_key, replay_state=buffer)

        learners, metrics = jax.lax.scan(one, policy.replace(replay=None), jax.random.split(key_update, K))
        train = train.replace(
            **{name: learners.replace(replay=policy.replay)}, key=key, grad_steps=counters.add(train.grad_steps, K)
        )
        return state.replace(train=train), jax.tree.map(lambda x: jnp.mean(x.astype(jnp.float32)), metrics)

    def classifiers(state: LearnerState, goals: it.GoalExamples) -> tuple[LearnerState, dict]:
        train, metrics = it.classifiers_step(c, networks, parts.learner, vice_update, replay, state.train, goals)
        return state.replace(train=train), metrics

    return Programs(
        record=jax.jit(record, donate_argnums=0),
        end_turn={name: jax.jit(functools.partial(end_turn, name=name), donate_argnums=0) for name in parts.roles},
        update={name: jax.jit(functools.partial(update, name=name), donate_argnums=0) for name in parts.roles},
        classifiers=jax.jit(classifiers, donate_argnums=0),
    )


def one_seed_run(train: ts.TrainState) -> it.RunState:
    """The learner's train state as the evaluation of a one-seed simulated run reads it
    (`RunState.train`, with a seeds axis of one): its policies without the replays, which no
    evaluation reads; no env or turn, which the learner has none of."""
    bare = train.replace(
        forward=train.forward.replace(replay=None),
        second=None if train.second is None else train.second.replace(replay=None),
    )
    return it.RunState(jax.tree.map(lambda x: x[None], bare), env=None, segment=None, turn_step=None)


def make_task_evaluation(config: RunConfig) -> Callable[[ts.TrainState, int], dict]:
    """`evaluation(train, transitions) -> {"eval/measure", "eval/success"}`, each [1, starts]: the
    evaluation of a one-seed simulated run of `config` (`iteration.make_evaluate`: the task policy's
    deterministic rollouts from the task's evaluation starts), of the learner's task policy. Its key
    is the run's evaluation stream (`experiments.train.evaluation_key`) folded with `transitions`, as
    a simulated run folds its env steps, so an evaluation at a count gives the same numbers whenever
    it runs; the train state's own key is never read."""
    iteration = it.make_iteration(config.iteration, 1)
    evaluate = it.make_evaluate(iteration, 1)
    stream = sim_train.evaluation_key(config)
    program = jax.jit(lambda train, key: evaluate(one_seed_run(train), key))

    def evaluation(train: ts.TrainState, transitions: int) -> dict:
        return jax.device_get(program(train, jax.random.fold_in(stream, transitions)))

    return evaluation


def evaluation_due(transitions: int, eval_every: int, env_steps: int) -> bool:
    """Whether the task policy is evaluated once `transitions` are held: every `eval_every` and at
    the run's end, as a simulated run is."""
    return transitions % eval_every == 0 or transitions == env_steps


def run_config_dict(config: RunConfig) -> dict:
    return {"robot_learner": 1, **checkpoint.config_to_dict(config)}


def initial_state(parts: Parts, run_dir: Path) -> LearnerState:
    """The run's newest checkpoint, or a fresh state with the VAE pretrained as `experiments.train` does."""
    config = parts.config
    uses_vae = config.iteration.method_spec.encoder == "vae"
    key = jax.random.key(config.seed)
    if checkpoint.latest_step(run_dir) is None:
        vae_state = sim_train.pretrained_vae(run_dir, config, parts, progress=False) if uses_vae else None
        # Placed on the device as a restored state is, so both compile to the same programs: with
        # XLA's persistent cache on, a learner started again compiles nothing.
        return jax.device_put(init_state(parts, key, vae_state), jax.devices()[0])
    fresh_vae = vae.init(parts.networks.vae, jax.random.key(0)) if uses_vae else None
    like = jax.eval_shape(lambda: init_state(parts, key, fresh_vae))
    try:
        # A resumed run may change its length (`--env-steps`), as a simulated one may.
        state, step = checkpoint.restore(run_dir, like, run_config_dict(config), ignore=RESUMABLE_CHANGES)
    except (checkpoint.CheckpointMismatch, checkpoint.CheckpointError) as error:
        raise LearnerError(str(error)) from error
    logger.info("learner: resumed from checkpoint %d (last transition held: %d)", step, int(state.held))
    return state


class Learner:
    """The learner's loop over a `LearnerLink`; `step` handles what arrived within a poll."""

    def __init__(
        self,
        parts: Parts,
        run_dir: Path,
        goals: it.GoalExamples,
        link: transport.LearnerLink,
        settings: LearnerSettings = LearnerSettings(),
    ):
        self.parts, self.run_dir, self.link, self.settings = parts, run_dir, link, settings
        self.programs = make_programs(parts)
        self.state = initial_state(parts, run_dir)
        self.goals = it.classifier_goals(parts.config.iteration, parts.networks, goals, self.state.train.vae)
        self.intake = Intake(held=int(self.state.held), saved=int(self.state.held))
        self.last_publish = -np.inf
        self.metrics: dict = {}
        self.evaluation, self.log = None, None
        if settings.eval_every is not None:
            self.evaluation = make_task_evaluation(parts.config)
            # Cut back to the checkpoint resumed from (emptied for a fresh start), as a resumed
            # simulated run's is: the evaluations after it come again.
            self.log = sim_train.metrics_writer(run_dir, resume=True, restored=checkpoint.latest_step(run_dir))
            if self.intake.held == -1:
                self.evaluate(0)

    def publish(self) -> None:
        self.link.publish(self.intake.status, policy_parameters(self.state, self.parts.roles))
        self.last_publish = time.monotonic()

    def save(self) -> None:
        intake = self.intake
        if intake.held == intake.saved:
            return
        checkpoint.save(
            self.run_dir,
            intake.held + 1,
            self.state,
            run_config_dict(self.parts.config),
            keep=self.settings.keep_checkpoints,
        )
        intake.saved = intake.held
        shown = {name: round(float(value), 4) for name, value in self.metrics.items()}
        grad_steps = counters.to_int(self.state.train.grad_steps)
        logger.info("learner: checkpoint at %d transitions, %d gradient steps; %s", intake.held + 1, grad_steps, shown)

    def evaluate(self, transitions: int) -> None:
        """The task policy's evaluation in the simulator, logged at step `transitions`."""
        self.log.write(transitions, sim_train.seed_means(self.evaluation(self.state.train, transitions)))

    def close(self) -> None:
        if self.log is not None:
            self.log.close()

    def take(self, message: dict) -> None:
        """One transition in sequence: into the turn, K updates, and at the turn's end the replay
        and the classifiers."""
        c, seq = self.parts.config.iteration, int(message["seq"])
        H, name = c.turn_length, acting_policy(self.parts, seq)
        p = self.programs
        self.state = p.record(self.state, message["obs"], message["action"], np.int32(seq), np.int32(seq % H))
        self.intake.held = seq
        if int(it.replay_of(self.state.train, name).num_segments) > 0:
            self.state, metrics = p.update[name](self.state)
            prefix = policies.METRICS_PREFIXES[name]
            self.metrics.update({f"{prefix}/{key}": value for key, value in metrics.items()})
        if seq % H == H - 1:
            self.state = p.end_turn[name](self.state, message["next_obs"])
            if it.trains_classifiers_after(c, turn_of(self.parts, seq)):
                for _ in range(c.vice_steps):
                    self.state, vice_metrics = p.classifiers(self.state, self.goals)
                    self.metrics.update(vice_metrics)
        transitions, eval_every = seq + 1, self.settings.eval_every
        # Logged before a checkpoint at the same count: a resume from it finds its evaluation there.
        if eval_every is not None and evaluation_due(transitions, eval_every, self.parts.config.env_steps):
            self.evaluate(transitions)
        if transitions % self.settings.checkpoint_every == 0:
            self.save()

    def step(self, until: int, timeout_ms: int = 50, limit: int = 64) -> None:
        """Handle what arrives within `timeout_ms`, taking transitions up to number `until` - 1
        (later ones come again from the actor's outbox, to a learner that goes on). Raises
        LearnerError when the actor says the next transition is lost."""
        for message in self.link.receive(timeout_ms, limit):
            if self.intake.held + 1 >= until:
                break
            verdict = self.intake.sort(message)
            if verdict == "take":
                self.take(message)
            elif verdict == "ask":
                self.publish()
        if time.monotonic() - self.last_publish >= self.settings.publish_every:
            self.publish()


def run_learner(learner: Learner, env_steps: int, stop) -> None:
    """Learn until `env_steps` transitions are held or `stop()`; a checkpoint is written either way,
    also when a lost transition ends the run with LearnerError."""
    intake = learner.intake
    try:
        while intake.held + 1 < env_steps and not stop():
            learner.step(until=env_steps)
    finally:
        learner.save()
        learner.close()
        logger.info(
            "learner: holds transitions 0..%d (%d duplicates and %d out of order dropped, %d re-sends asked)",
            intake.held,
            intake.duplicates,
            intake.gaps,
            intake.resends,
        )
