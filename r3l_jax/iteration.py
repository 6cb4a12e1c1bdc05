"""R3L's collect-and-update cycle (Algorithm 1 of the paper) as pure functions of one run state.

One call of the cycle, for every seed at once (`jax.vmap`, each device mapping its own seeds:
`r3l_jax.sharding`):

    for each policy of the method (the task policy pi_0, then the second policy pi_1 if any):
        H env steps with that policy, each followed by `updates_per_step` updates of that policy
        (replay sample -> reward from the current classifier / RND / true reward, each divided
        by its running std -> RND predictor step -> SAC step); the turn's H transitions then
        enter the replay (Algorithm 1, line "D <- D u tau_i"), and n_VICE steps of each
        classifier follow: goal examples against negatives from the policy's replay
        (`vice_cadence="cycle"`: once after the last turn instead)

A step's updates read only the replay, never the step's own outcome, so they run while the C
engine steps the physics on a host thread (`overlap_physics`; the numbers are the same either way).

The environment is never reset unless the method is episodic (then before every turn of the
task policy, so an episode is one turn of H steps and the replay's segments never straddle a
reset); `handover_finger_reset` moves only the claw back to its reset pose before every turn.
Metrics are the means over the cycle's steps, returned once per call.

How the program is cut: the whole cycle is one jitted program (a `lax.scan` of H steps per turn)
on every backend. XLA:CPU runs `lax.conv` gradients inside a rolled loop far slower than as
separate programs; the patch convolutions (`Config.conv_impl`, the default) have no such cost, so
the one program outruns the per-step loop on a CPU too (`python -m benchmarks.train_throughput`;
benchmarks/results/decisions_without_raw_output.md). The per-step cut stays as `program="step"`:
the same pure functions compiled one env step at a time and driven from Python, the structure of
the authors' loop, which the benchmark measures against.

How the code is laid out: each piece of the cycle (`env_step`, `update_policy`, `begin_turn`,
`end_turn`, `classifier_training_step`, ...) is a module function of the build's static `Parts` and
the run state. `run_cycle` is the cycle's control flow, written once; `traced_pieces` runs it as
the one program (its repeats `lax.scan`s), `compiled_pieces` as the per-step cut (each piece
compiled alone, its repeats Python loops).

Deviations from the authors' code (kept as options where they change results): one replay D
shared by both policies, as Algorithm 1 says (`shared_replay=False`: one pool per policy, VICE
negatives from the task policy's pool, as the code did); n_VICE classifier steps after every turn
as Algorithm 1, where the code trained after every 2000 env steps.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh

import envs
from envs.env import reset_fingers
from r3l_jax import counters, methods, sac, sharding, vae, vice
from r3l_jax import train_state as ts
from r3l_jax.config import Config, ObsSpec, latent_obs_spec, pixel_obs_spec, state_obs_spec
from r3l_jax.policies import PolicySpec, policy_specs
from r3l_jax.replay import Replay, ReplayState, make_replay

# The authors' frozen VAE per task (latent size, beta): facts section 4.5.
VAE_SIZES = {"valve": (16, 0.5), "beads": (16, 1.0), "free_object": (32, 0.5)}


@dataclasses.dataclass(frozen=True)
class IterationConfig:
    """Static settings of the iteration; the learners' sizes are in `learner` (obs specs are
    derived from the method and the task by `learner_config`, so they are not set here)."""

    task: str = "valve"
    method: str = "r3l"
    learner: Config = Config()
    # H: steps of a turn before the other policy takes over, and of an evaluation rollout. 50 is
    # MAX_PATH_LENGTH of the authors' last R3L-era configs (facts section 2.4).
    turn_length: int = 50
    # Environments per seed: 1 is one robot, as in the paper; more is a farm sharing one learner.
    num_envs: int = 1
    # Gradient steps of the acting policy per batched env step; the update-to-data ratio is
    # updates_per_step / num_envs (1, as the authors, for one env).
    updates_per_step: int = 1
    vice_steps: int = 5  # n_VICE
    # When the classifiers train n_VICE steps: after every turn, as Algorithm 1 (so every method
    # trains them as often per env step), or once per alternation cycle (the cadence of runs made
    # before this setting, which gave a two-policy method half the classifier steps per env step).
    vice_cadence: Literal["turn", "cycle"] = "turn"
    # What the VICE classifier and RND read in a method with the frozen VAE: 'pixels' (the
    # authors') or 'latent', the VAE's latent mean (RND with the joint angles and last action, as it
    # reads them beside the pixels). Beyond the paper: with 'latent' no update runs a convolution,
    # and the replay keeps no pixels. A method with no VAE has no latent and reads pixels.
    reward_obs: Literal["pixels", "latent"] = "pixels"
    # c_ext and c_RND of (the task policy, the second policy): the authors' ext_reward_coeffs and
    # rnd_int_rew_coeffs, all 1. A term the method does not give a policy stays off at any weight.
    extrinsic_weights: tuple[float, float] = (1.0, 1.0)
    rnd_weights: tuple[float, float] = (1.0, 1.0)
    replay_capacity: int = 500_000  # transitions per buffer
    shared_replay: bool = True
    image_size: int = 32
    physics: str = "auto"
    # The model version (`envs.scene.CONTACT_SETS`): results name it, and a run made with the
    # fingers touching only the object ("object", every run made before the claw collided) resumes
    # only as that.
    contacts: Literal["claw", "object"] = "claw"
    # Env steps, at the start of every turn of a reset-free method, that command the claw's reset
    # pose while the object stays where it is: the authors' reset-free valve and free object sent
    # it for 15 steps at every handover (their beads, none). Beyond Algorithm 1, and 0 (off) by
    # default. Those steps enter no replay and count as no env steps, as they were not samples there.
    handover_finger_reset: int = 0
    # Which of the task's reset states a reset controller learns toward (`envs.Task.reset_goals`).
    reset_goal: int = 0
    program: Literal["cycle", "step"] = "cycle"
    # Run each step's updates while the C engine steps the physics on host threads (same numbers,
    # less time; `benchmarks/train_throughput.py --physics-overlap` measures both).
    overlap_physics: bool = True

    def __post_init__(self):
        if self.task not in envs.TASKS:
            raise ValueError(f"unknown task {self.task!r}; valid tasks: {', '.join(envs.TASKS)}")
        methods.get(self.method)
        for name in ("turn_length", "num_envs", "updates_per_step", "replay_capacity"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("vice_steps", "handover_finger_reset"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name, choices in (
            ("program", ("cycle", "step")),
            ("vice_cadence", ("turn", "cycle")),
            ("reward_obs", ("pixels", "latent")),
        ):
            if getattr(self, name) not in choices:
                raise ValueError(f"{name} must be one of {', '.join(choices)}, got {getattr(self, name)!r}")
        for name in ("extrinsic_weights", "rnd_weights"):
            weights = getattr(self, name)
            if len(weights) != 2 or not all(np.isfinite(w) for w in weights):
                raise ValueError(f"{name} must be two finite numbers (task policy, second policy), got {weights}")
        for policy in self.policies:
            if policy.extrinsic_weight == 0 and policy.rnd_weight == 0:
                which = "task" if policy.name == "forward" else policy.name
                raise ValueError(f"the reward weights leave the {which} policy of {self.method} no reward")

    @property
    def method_spec(self) -> methods.Method:
        return methods.get(self.method)

    @property
    def policies(self) -> tuple[PolicySpec, ...]:
        """The method's policies with this run's reward weights on them."""
        return policy_specs(self.method_spec, self.extrinsic_weights, self.rnd_weights)

    @property
    def rewards_read_latent(self) -> bool:
        return self.reward_obs == "latent" and self.method_spec.encoder == "vae"


PAPER_LEARNER = Config()


def default_learner(task: str, base: Config = PAPER_LEARNER) -> Config:
    """The paper's learners with the authors' VAE size for `task`."""
    latent_dim, beta = VAE_SIZES[task]
    return dataclasses.replace(base, vae=dataclasses.replace(base.vae, latent_dim=latent_dim, beta=beta))


def learner_config(config: IterationConfig, state_dim: int) -> Config:
    """`config.learner` with what each network observes set from the method."""
    method, learner = config.method_spec, config.learner
    obs = pixel_obs_spec(config.image_size) if method.observation == "pixels" else state_obs_spec(state_dim)
    latent = latent_obs_spec(learner.vae.latent_dim)
    sac_obs = latent if method.encoder == "vae" else None
    rnd_obs, vice_obs = (
        (latent, ObsSpec(None, (0, 0, 0), latent.vector_dims[:1])) if config.rewards_read_latent else (None, None)
    )
    return dataclasses.replace(
        learner,
        obs=obs,
        sac=dataclasses.replace(learner.sac, obs=sac_obs),
        rnd=dataclasses.replace(learner.rnd, obs=rnd_obs),
        vice=dataclasses.replace(learner.vice, obs=vice_obs),
    )


@struct.dataclass
class Segment:
    """The turn being collected: observations [H + 1, E, ...], transitions [H, E, ...]."""

    observations: dict
    transitions: dict


@struct.dataclass
class RunState:
    """Everything one seed carries from cycle to cycle (a checkpoint is exactly this)."""

    train: ts.TrainState
    env: envs.State  # leaves [E, ...]
    segment: Segment
    turn_step: jax.Array  # index of the next step within the current turn


@struct.dataclass
class GoalExamples:
    """Success examples for each classifier, as observation dicts [N, ...] (shared by all seeds); the
    cycle takes them as `classifier_goals` gives them."""

    forward: dict | None
    second: dict | None


@dataclasses.dataclass(frozen=True, eq=False)
class Parts:
    """What one build of the iteration is made of, static: every piece below takes it as its first
    argument, so each can be traced, compiled or called alone."""

    config: IterationConfig
    env: envs.Env  # the envs of the seeds one device maps, E of each
    learner: Config
    networks: ts.Networks
    replay: Replay
    policy_updates: dict[str, Callable]  # policy name -> `train_state.make_policy_update`
    vice_update: Callable | None


def build_parts(config: IterationConfig, seeds_per_device: int, memory_bytes: int | None = None) -> Parts:
    """The env, the learners, the replay and the update functions of `config`, for the seeds one
    device maps (`memory_bytes` bounds the replay: `replay.make_replay`)."""
    method = config.method_spec
    env = envs.load(
        config.task,
        physics=config.physics,
        contacts=config.contacts,
        num_envs=seeds_per_device * config.num_envs,
        image_size=config.image_size if method.observation == "pixels" else None,
    )
    learner = learner_config(config, env.state_obs_size)
    networks = ts.make_networks(
        learner, with_vice=method.uses_vice, with_rnd=method.uses_rnd, with_vae=method.encoder == "vae"
    )
    E = config.num_envs
    example_env = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.key(0), E))
    example_vae = (
        jax.eval_shape(lambda key: vae.init(networks.vae, key), jax.random.key(0)) if method.encoder == "vae" else None
    )
    one_obs = jax.eval_shape(functools.partial(observe, config, networks), example_env, example_vae)
    one_transition = jax.eval_shape(functools.partial(transition, config), example_env, jnp.zeros((E, env.action_size)))
    replay = make_replay(
        jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape[1:], s.dtype), one_obs),
        jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape[1:], s.dtype), one_transition),
        capacity=config.replay_capacity,
        segment_length=config.turn_length,
        num_envs=E,
        num_seeds=seeds_per_device * (1 if config.shared_replay or method.second is None else 2),
        memory_bytes=memory_bytes,
    )
    policy_updates = {
        policy.name: ts.make_policy_update(networks, learner, replay, policy) for policy in config.policies
    }
    vice_update = None if networks.vice is None else vice.make_update(networks.vice, learner)
    return Parts(config, env, learner, networks, replay, policy_updates, vice_update)


def _nothing_measured(dtype) -> Any:
    return jnp.array(jnp.nan if jnp.issubdtype(dtype, jnp.floating) else 0, dtype)


def _mean_metrics(metrics: dict) -> dict:
    return jax.tree.map(lambda x: jnp.mean(x, axis=0), metrics)


def _mean_of(metrics: list[dict]) -> dict:
    return jax.tree.map(lambda *xs: jnp.mean(jnp.stack(xs), axis=0), *metrics)


def _prefixed(prefix: str, metrics: dict) -> dict:
    return {f"{prefix}/{name}": value for name, value in metrics.items()}


def _write(buffer: dict, index: jax.Array, item: dict) -> dict:
    return jax.tree.map(lambda b, x: b.at[index].set(x), buffer, item)


def observe(config: IterationConfig, networks: ts.Networks, env_state: envs.State, vae_state) -> dict:
    """What the learners see of a batch of env states (and what the replay keeps)."""
    if config.method_spec.observation == "state":
        return {"state": env_state.metrics["state_obs"]}
    return learner_observation(config, networks, env_state.obs, vae_state)


def learner_observation(config: IterationConfig, networks: ts.Networks, obs: dict, vae_state) -> dict:
    """What the learners see of on-board observations (pixels, claw_qpos, last_action; any batch
    shape) of a pixel method, and what the replay keeps of them."""
    obs = dict(obs)
    if config.method_spec.encoder == "vae":
        # Stored once at collection, so no SAC update of a VAE method runs a convolution.
        obs["latent"] = vae.encode(networks.vae, vae_state.params, obs["pixels"])
        if config.rewards_read_latent:
            del obs["pixels"]  # no learner reads them again
    return obs


def transition(config: IterationConfig, next_env: envs.State, action: jax.Array) -> dict:
    """What the replay keeps of a step beside its observations: the action, and the true reward
    where a policy learns from it."""
    stores_true_reward = any(policy.extrinsic == "true" for policy in config.policies)
    return {"action": action, **({"reward": next_env.reward} if stores_true_reward else {})}


def init_run(parts: Parts, key: jax.Array, vae_state) -> RunState:
    """A fresh run of one seed: its learners (with `vae_state`, the frozen VAE, or None), its envs
    reset, an empty turn."""
    config = parts.config
    key_train, key_env = jax.random.split(key)
    train = ts.make_train_state(
        parts.networks,
        parts.learner,
        parts.replay,
        key_train,
        policies=config.policies,
        vae_state=vae_state,
        shared_replay=config.shared_replay,
    )
    env_state = jax.vmap(parts.env.reset)(jax.random.split(key_env, config.num_envs))
    H, E = config.turn_length, config.num_envs
    segment = Segment(
        jax.tree.map(lambda s: jnp.zeros((H + 1, E) + s.shape, s.dtype), parts.replay.observation_spec),
        jax.tree.map(lambda s: jnp.zeros((H, E) + s.shape, s.dtype), parts.replay.transition_spec),
    )
    return RunState(train, env_state, segment, jnp.zeros((), jnp.int32))


def replay_owner(train: ts.TrainState, name: str) -> str:
    """Which policy holds the buffer policy `name` learns from and adds to: its own, or the forward
    policy's shared one."""
    return name if getattr(train, name).replay is not None else "forward"


def replay_of(train: ts.TrainState, name: str) -> ReplayState:
    """The buffer policy `name` learns from."""
    return getattr(train, replay_owner(train, name)).replay


def holds_a_turn(buffer: ReplayState) -> jax.Array:
    """Whether updates may start: once the buffer holds one turn (the authors: 50 samples)."""
    return buffer.num_segments > 0


def update_policy(
    parts: Parts, name: str, learners: ts.PolicyState, buffer: ReplayState, key: jax.Array, may_start=True
) -> tuple[ts.PolicyState, dict, jax.Array]:
    """`updates_per_step` updates of policy `name`'s `learners` from `buffer` once it holds a turn
    (before that, the learners stay as they are, the losses read NaN, which the log keeps as no
    value, and the non-finite flags False), and the loop's final count. The trip count reads
    `may_start`, so the updates start only once it exists."""
    keys = jax.random.split(key, parts.config.updates_per_step)
    trips = jnp.where(holds_a_turn(buffer) & may_start, parts.config.updates_per_step, 0)

    def one_update(carry):
        count, learners, _ = carry
        learners, metrics = parts.policy_updates[name](learners, keys[count], replay_state=buffer)
        return count + 1, learners, metrics

    shapes = jax.eval_shape(one_update, (0, learners, None))[2]
    no_metrics = jax.tree.map(lambda x: jnp.full(x.shape, _nothing_measured(x.dtype)), shapes)
    count, learners, metrics = jax.lax.while_loop(
        lambda carry: carry[0] < trips, one_update, (jnp.int32(0), learners, no_metrics)
    )
    return learners, metrics, count


def env_step(parts: Parts, run: RunState, name: str) -> tuple[RunState, dict]:
    """One batched env step of policy `name` written into the turn's segment, and its updates
    (Algorithm 1's inner loop)."""
    config, env = parts.config, parts.env
    train = run.train
    key, key_act, key_update = jax.random.split(train.key, 3)
    obs = observe(config, parts.networks, run.env, train.vae)
    policy = getattr(train, name)
    action = sac.act(parts.networks.sac, policy.sac, obs, key_act)
    buffer = replay_of(train, name)
    learners = policy.replace(replay=None)  # the updates read the buffer, never write it
    if config.overlap_physics:
        # The updates read neither the action's outcome nor this step's transition, so they run
        # between the physics' launch and its collection: the device updates while the C engine
        # steps on a host thread. The data dependencies pin that order.
        launched = jax.vmap(env.launch_step)(run.env, action)
        may_start = jnp.all(jax.vmap(env.step_launched)(launched))
        learners, metrics, count = update_policy(parts, name, learners, buffer, key_update, may_start)
        next_env = jax.vmap(env.finish_step, in_axes=(0, None))(launched, count)
    else:
        next_env = jax.vmap(env.step)(run.env, action)
        learners, metrics, _ = update_policy(parts, name, learners, buffer, key_update)
    policy = learners.replace(replay=policy.replay)
    segment = Segment(
        _write(run.segment.observations, run.turn_step, obs),
        _write(run.segment.transitions, run.turn_step, transition(config, next_env, action)),
    )
    updates = jnp.where(holds_a_turn(buffer), config.updates_per_step, 0)
    train = train.replace(
        **{name: policy},
        key=key,
        env_steps=counters.add(train.env_steps, config.num_envs),
        grad_steps=counters.add(train.grad_steps, updates),
    )
    measures = {
        f"train/{k}": jnp.mean(next_env.metrics[k].astype(jnp.float32))
        for k in ("eval_measure", "success", "true_reward", "physics_diverged", "nan_action")
    }
    diagnostics = jax.vmap(parts.env.task.diagnostics)(next_env.metrics)
    measures |= {f"train/{k}": jnp.mean(v) for k, v in diagnostics.items()}
    return RunState(train, next_env, segment, run.turn_step + 1), {**metrics, **measures}


def begin_turn(parts: Parts, run: RunState, name: str) -> RunState:
    """Before policy `name`'s turn: an episodic method's task policy starts from a fresh draw of
    the task's starts; a reset-free one's claw moves to its reset pose with `handover_finger_reset`."""
    config, env = parts.config, parts.env
    if config.method_spec.resets != "episodic":
        if config.handover_finger_reset:
            return run.replace(env=reset_fingers(env, run.env, config.handover_finger_reset))
        return run
    if name != "forward":
        return run
    E = config.num_envs
    key, key_start, key_state = jax.random.split(run.train.key, 3)
    starts = jax.vmap(env.task.sample_start)(jax.random.split(key_start, E))
    env_state = jax.vmap(env.reset_to)(jax.random.split(key_state, E), starts)
    return run.replace(env=env_state, train=run.train.replace(key=key))


def end_turn(parts: Parts, run: RunState, name: str) -> tuple[RunState, dict]:
    """The state the turn ended in completes the segment, which enters the policy's replay. Metrics:
    the task's measure in that state, the end of a training path as an evaluation rollout's end is
    the end of its path (the training-time measure the paper's Fig. 4 counts)."""
    train = run.train
    last = observe(parts.config, parts.networks, run.env, train.vae)
    observations = _write(run.segment.observations, parts.config.turn_length, last)
    owner = replay_owner(train, name)
    policy = getattr(train, owner)
    policy = policy.replace(replay=parts.replay.add(policy.replay, observations, run.segment.transitions))
    run = run.replace(train=train.replace(**{owner: policy}), turn_step=jnp.zeros((), jnp.int32))
    return run, {"train/turn_end_measure": jnp.mean(run.env.metrics["eval_measure"].astype(jnp.float32))}


def classifier_training_step(parts: Parts, run: RunState, goals: GoalExamples) -> tuple[RunState, dict]:
    """One step of every classifier of the run (`classifiers_step`)."""
    train, metrics = classifiers_step(
        parts.config, parts.networks, parts.learner, parts.vice_update, parts.replay, run.train, goals
    )
    return run.replace(train=train), metrics


def classifiers_step(
    config: IterationConfig,
    networks: ts.Networks,
    learner: Config,
    vice_update: Callable,
    replay: Replay,
    train: ts.TrainState,
    goals: GoalExamples,
) -> tuple[ts.TrainState, dict]:
    """One step of every classifier: `batch_size` goal examples against as many replay images (of a
    train state, so the robot's learner takes it too)."""
    metrics = {}
    policies = config.policies
    key, *keys = jax.random.split(train.key, 1 + len(policies))
    batch = learner.vice.batch_size
    for spec, step_key in zip(policies, keys):
        if not spec.owns_classifier:
            continue
        examples = goals.forward if spec.goal == "task" else goals.second
        if config.rewards_read_latent and "latent" not in examples:
            raise ValueError("the classifiers read latents here: give them the goals `classifier_goals` makes")
        policy = getattr(train, spec.name)
        classifier, step_metrics = classifier_step(
            vice_update, policy.vice, examples, replay, replay_of(train, spec.name), batch, step_key
        )
        train = train.replace(**{spec.name: policy.replace(vice=classifier)})
        metrics.update(_prefixed(spec.metrics_prefix, step_metrics))
    return train.replace(key=key), metrics


def classifier_goals(config: IterationConfig, networks: ts.Networks, goals: GoalExamples, vae_state) -> GoalExamples:
    """The goal examples as the classifiers read them. With rewards on latents, each image's latent
    under the frozen VAE (`vae_state` of one seed: every seed shares it), encoded once for the run
    rather than again at every classifier step; else the observations as they are."""
    if not config.rewards_read_latent:
        return goals
    encode = jax.jit(functools.partial(vae.encode, networks.vae))

    def latents(examples: dict | None) -> dict | None:
        return None if examples is None else {"latent": encode(vae_state.params, examples["pixels"])}

    return GoalExamples(latents(goals.forward), latents(goals.second))


def classifier_step(
    vice_update: Callable,
    classifier: vice.VICEState,
    examples: dict,
    replay: Replay,
    buffer: ReplayState,
    batch_size: int,
    key: jax.Array,
) -> tuple[vice.VICEState, dict]:
    """One classifier step: `batch_size` goal examples drawn from `examples` (as `classifier_goals`
    gives them) against as many observations of `buffer`."""
    key_goal, key_negative, key_update = jax.random.split(key, 3)
    pick = jax.random.randint(key_goal, (batch_size,), 0, jax.tree.leaves(examples)[0].shape[0])
    positives = jax.tree.map(lambda x: x[pick], examples)
    negatives = replay.sample(buffer, key_negative, batch_size)["obs"]
    return vice_update(classifier, positives, negatives, key_update)


def trains_classifiers_after(config: IterationConfig, turn: int) -> bool:
    """Whether n_VICE classifier steps follow the cycle's turn number `turn`: every turn, or only
    the last (`vice_cadence`); none in a method without a classifier, or with n_VICE = 0."""
    if not config.method_spec.uses_vice or config.vice_steps == 0:
        return False
    return config.vice_cadence == "turn" or turn == len(config.policies) - 1


@dataclasses.dataclass(frozen=True)
class Pieces:
    """How the cycle's pieces run, for `run_cycle`: the piece functions above with the build's parts
    bound, traced into one program (`traced_pieces`) or each compiled alone (`compiled_pieces`).
    `repeat(step, run, n)` runs `step` (run -> (run, metrics)) n times and returns the final run
    with the metrics' means over the n; `mean` is the mean of a list of metrics."""

    begin_turn: Callable[[RunState, str], RunState]
    env_step: Callable[[RunState, str], tuple[RunState, dict]]
    end_turn: Callable[[RunState, str], tuple[RunState, dict]]
    classifier_training_step: Callable[[RunState, GoalExamples], tuple[RunState, dict]]
    repeat: Callable[[Callable, RunState, int], tuple[RunState, dict]]
    mean: Callable[[list[dict]], dict]


def run_cycle(config: IterationConfig, pieces: Pieces, run: RunState, goals: GoalExamples) -> tuple[RunState, dict]:
    """One alternation cycle of `config`: each policy's turn of H env steps (each with its updates)
    enters the replay, and the classifiers train after the turns `trains_classifiers_after` names.
    Metrics: each turn's means under its policy's prefix, and the classifiers' means over their
    trainings. Which piece runs when is decided here, how each runs by `pieces`."""
    metrics, classifier_metrics = {}, []
    for turn, policy in enumerate(config.policies):
        run = pieces.begin_turn(run, policy.name)
        step = functools.partial(pieces.env_step, name=policy.name)
        run, turn_metrics = pieces.repeat(step, run, config.turn_length)
        run, end_metrics = pieces.end_turn(run, policy.name)
        metrics.update(_prefixed(policy.metrics_prefix, turn_metrics | end_metrics))
        if trains_classifiers_after(config, turn):
            run, trained = pieces.repeat(lambda r: pieces.classifier_training_step(r, goals), run, config.vice_steps)
            classifier_metrics.append(trained)
    if classifier_metrics:
        metrics.update(pieces.mean(classifier_metrics))
    return run, metrics


def traced_pieces(parts: Parts) -> Pieces:
    """The pieces as plain functions, for one program of the whole cycle: each repeat a `lax.scan`."""

    def repeat(step: Callable, run: RunState, times: int) -> tuple[RunState, dict]:
        run, metrics = jax.lax.scan(lambda r, _: step(r), run, None, length=times)
        return run, _mean_metrics(metrics)

    return Pieces(
        begin_turn=functools.partial(begin_turn, parts),
        env_step=functools.partial(env_step, parts),
        end_turn=functools.partial(end_turn, parts),
        classifier_training_step=functools.partial(classifier_training_step, parts),
        repeat=repeat,
        mean=_mean_of,
    )


def compiled_pieces(parts: Parts, mesh: Mesh) -> Pieces:
    """Each piece its own jitted, seed-mapped program (one per policy where it depends on the
    policy), each repeat a Python loop over calls of them: the structure of the authors' loop."""

    def compiled(piece: Callable, in_axes: int | tuple = 0) -> Callable:
        return jax.jit(sharding.map_seeds(piece, mesh, in_axes), donate_argnums=0)

    def per_policy(piece: Callable) -> Callable:
        programs = {
            policy.name: compiled(functools.partial(piece, parts, name=policy.name)) for policy in parts.config.policies
        }
        return lambda run, name: programs[name](run)

    mean = jax.jit(_mean_of)

    def repeat(step: Callable, run: RunState, times: int) -> tuple[RunState, dict]:
        metrics = []
        for _ in range(times):
            run, step_metrics = step(run)
            metrics.append(step_metrics)
        return run, mean(metrics)

    return Pieces(
        begin_turn=per_policy(begin_turn),
        env_step=per_policy(env_step),
        end_turn=per_policy(end_turn),
        classifier_training_step=compiled(functools.partial(classifier_training_step, parts), in_axes=(0, None)),
        repeat=repeat,
        mean=mean,
    )


# Compared and hashed by identity: `make_iteration` hands out one per build, and the evaluation
# builders below cache their jitted programs on it.
@dataclasses.dataclass(frozen=True, eq=False)
class Iteration:
    """The built program. `init(key, vae_state)` and `cycle(states, goals)` take and return
    seed-batched states, each device of `placement.mesh` holding its own seeds (`r3l_jax.sharding`),
    which `placement` places and gathers; `cycle` donates its input."""

    parts: Parts
    placement: sharding.Placement
    init: Callable[[jax.Array, Any], RunState]
    cycle: Callable[[RunState, GoalExamples], tuple[RunState, dict]]

    @property
    def config(self) -> IterationConfig:
        return self.parts.config

    @property
    def env(self) -> envs.Env:
        return self.parts.env

    @property
    def learner(self) -> Config:
        return self.parts.learner

    @property
    def networks(self) -> ts.Networks:
        return self.parts.networks

    @property
    def replay(self) -> Replay:
        return self.parts.replay

    @property
    def program(self) -> str:
        return self.config.program

    @property
    def env_steps_per_cycle(self) -> int:
        return env_steps_per_cycle(self.config)

    def classifier_goals(self, goals: GoalExamples, vae_state) -> GoalExamples:
        """`goals` as this build's classifiers read them (module `classifier_goals`)."""
        return classifier_goals(self.config, self.networks, goals, vae_state)


def env_steps_per_cycle(config: IterationConfig) -> int:
    """Env steps per seed of one cycle: every policy's turn, in each of the seed's envs."""
    return config.turn_length * config.num_envs * len(config.policies)


# Built programs are pure, so one process asking twice for the same one (a run resumed or extended
# in place, the tests) gets the first, with its compiled executables.
@functools.lru_cache(maxsize=16)
def make_iteration(
    config: IterationConfig, num_seeds: int, memory_bytes: int | None = None, mesh: Mesh | None = None
) -> Iteration:
    """Build the env, the learners and the seed-batched, jitted cycle for `config`, its seeds spread
    over `mesh` (default: `sharding.seed_mesh(num_seeds)`, every visible device that fits)."""
    mesh = sharding.seed_mesh(num_seeds) if mesh is None else mesh
    # Each device steps, stores and sizes the buffers of its own seeds only.
    parts = build_parts(config, sharding.seeds_per_device(num_seeds, mesh), memory_bytes)
    if config.program == "cycle":
        one_program = functools.partial(run_cycle, config, traced_pieces(parts))
        cycle = jax.jit(sharding.map_seeds(one_program, mesh, in_axes=(0, None)), donate_argnums=0)
    else:
        cycle = functools.partial(run_cycle, config, compiled_pieces(parts, mesh))
    init = jax.jit(sharding.map_seeds(functools.partial(init_run, parts), mesh))
    return Iteration(parts, sharding.Placement(mesh, num_seeds), init, cycle)


def _policy_rollout(iteration: Iteration, env: envs.Env, train: ts.TrainState, key: jax.Array, starts: jax.Array):
    """The task policy's mean action for H steps from each of `starts`: the final env states and
    the qpos of every step, [H + 1, starts, nq]."""

    def step(env_state, _):
        obs = observe(iteration.config, iteration.networks, env_state, train.vae)
        action = sac.act(iteration.networks.sac, train.forward.sac, obs, key, deterministic=True)
        next_state = jax.vmap(env.step)(env_state, action)
        return next_state, next_state.physics.qpos

    first = jax.vmap(env.reset_to)(jax.random.split(key, starts.shape[0]), starts)
    final, qpos = jax.lax.scan(step, first, None, length=iteration.config.turn_length)
    return final, jnp.concatenate([first.physics.qpos[None], qpos])


def _evaluation_env(iteration: Iteration, num_envs: int) -> envs.Env:
    config = iteration.config
    return envs.load(
        config.task,
        physics=config.physics,
        contacts=config.contacts,
        num_envs=num_envs,
        image_size=iteration.env.config.image_size,
    )


@functools.lru_cache(maxsize=16)
def make_evaluate(iteration: Iteration, num_seeds: int) -> Callable[[RunState, jax.Array], dict]:
    """`evaluate(states, key) -> {"eval/measure", "eval/success"}`, each [seeds, starts]: the task
    policy's mean action for H steps from every evaluation start of the task (the authors' protocol:
    deterministic rollouts as long as a training turn), measured at the last step.

    It runs on env copies of its own and never touches the training state's key, so turning
    evaluation on or off changes no training number.
    """
    starts = jnp.asarray(iteration.env.eval_starts)
    mesh = iteration.placement.mesh
    env = _evaluation_env(iteration, sharding.seeds_per_device(num_seeds, mesh) * starts.shape[0])

    def measures(train: ts.TrainState, key: jax.Array) -> dict:
        final, _ = _policy_rollout(iteration, env, train, key, starts)
        return {
            "eval/measure": final.metrics["eval_measure"],
            "eval/success": final.metrics["success"].astype(jnp.float32),
        }

    per_seed = sharding.map_seeds(measures, mesh, in_axes=(0, None))
    return jax.jit(lambda states, key: per_seed(states.train, key))


@functools.lru_cache(maxsize=16)
def make_evaluation_trajectories(iteration: Iteration, start_indices: tuple[int, ...]) -> Callable:
    """`trajectories(train_state_of_one_seed, key) -> qpos [H + 1, len(start_indices), nq]`: the
    evaluation rollouts from the chosen starts, for videos."""
    starts = jnp.asarray(iteration.env.eval_starts)[jnp.asarray(start_indices)]
    env = _evaluation_env(iteration, len(start_indices))
    return jax.jit(lambda train, key: _policy_rollout(iteration, env, train, key, starts)[1])


def goal_observations(method: methods.Method, examples: dict[str, np.ndarray]) -> dict:
    """The part of `envs.goals` examples a classifier reads: the image, or the state vector."""
    if method.observation == "state":
        return {"state": jnp.asarray(examples["state_obs"])}
    return {"pixels": jnp.asarray(examples["pixels"])}
