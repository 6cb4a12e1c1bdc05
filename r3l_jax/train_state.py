"""The one train state of R3L's learners and its builders (`r3l_jax.checkpoint` saves and restores it).

`TrainState` holds, for the forward (task) policy and the second policy (R3L's perturbation
controller or a reset controller), a `PolicyState`: its SAC agent, its own RND pair and VICE
classifier where the method has them (the authors kept one of each per policy), its replay buffer
and its reward normalisers. The frozen VAE, two overflow-safe counters and the rng key complete it.
Which learners exist is data (each policy's `policies.PolicySpec`), so every method of the paper is
one `make_train_state` call; absent learners are `None`, which is an empty pytree. The iteration
adds the environment state beside it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from r3l_jax import counters, rnd, sac, vae, vice
from r3l_jax.config import Config
from r3l_jax.gradients import any_nonfinite
from r3l_jax.policies import R3L_POLICIES, PolicySpec
from r3l_jax.replay import Replay, ReplayState
from r3l_jax.running_stats import RunningMean, RunningScale, center, init_running_mean, init_running_scale, normalize


@struct.dataclass
class PolicyState:
    sac: sac.SACState
    rnd: rnd.RNDState | None
    vice: vice.VICEState | None
    replay: ReplayState | None  # None: the policy learns from another policy's buffer (one shared D)
    extrinsic_reward_scale: RunningScale
    rnd_reward_scale: RunningScale
    extrinsic_reward_mean: RunningMean | None = None  # with `Config.extrinsic_reward_centering`


# Field order is leaf order, which every checkpoint's layout follows: keep it.
@struct.dataclass
class TrainState:
    forward: PolicyState
    second: PolicyState | None  # pi_1 of a method with two policies (`policies.SLOTS`)
    vae: vae.VAEState | None
    env_steps: counters.UInt64
    grad_steps: counters.UInt64
    key: jax.Array


class Networks(NamedTuple):
    """Static modules and optimizers of every learner (not part of the pytree)."""

    sac: sac.SACNetworks
    vice: vice.VICENetworks | None
    rnd: rnd.RNDNetworks | None
    vae: vae.VAENetworks | None


class Updates(NamedTuple):
    sac: Any
    vice: Any
    rnd: Any
    vae: Any


def make_networks(config: Config, *, with_vice: bool = True, with_rnd: bool = True, with_vae: bool = False) -> Networks:
    return Networks(
        sac.make_networks(config),
        vice.make_networks(config) if with_vice else None,
        rnd.make_networks(config) if with_rnd else None,
        vae.make_networks(config) if with_vae else None,
    )


def make_updates(networks: Networks, config: Config) -> Updates:
    """Each learner's `make_update`, for the learners that exist."""

    def maybe(module, nets):
        return None if nets is None else module.make_update(nets, config)

    return Updates(
        sac.make_update(networks.sac, config),
        maybe(vice, networks.vice),
        maybe(rnd, networks.rnd),
        maybe(vae, networks.vae),
    )


def make_policy_state(
    networks: Networks, config: Config, replay: Replay | None, policy: PolicySpec, key: jax.Array
) -> PolicyState:
    """A fresh state of `policy`'s learners: SAC and the reward learners it owns."""
    key_sac, key_rnd, key_vice = jax.random.split(key, 3)
    owned = (("vice", policy.owns_classifier, networks.vice), ("rnd", policy.owns_rnd, networks.rnd))
    for name, wanted, nets in owned:
        if wanted and nets is None:
            raise ValueError(f"a policy needs {name}, but make_networks was called without it")
    return PolicyState(
        sac=sac.init(networks.sac, config, key_sac),
        rnd=rnd.init(networks.rnd, config, key_rnd) if policy.owns_rnd else None,
        vice=vice.init(networks.vice, config, key_vice) if policy.owns_classifier else None,
        replay=None if replay is None else replay.init(),
        extrinsic_reward_scale=init_running_scale(),
        rnd_reward_scale=init_running_scale(),
        extrinsic_reward_mean=init_running_mean() if config.extrinsic_reward_centering else None,
    )


def make_train_state(
    networks: Networks,
    config: Config,
    replay: Replay,
    key: jax.Array,
    *,
    policies: tuple[PolicySpec, ...] = R3L_POLICIES,
    vae_state: vae.VAEState | None = None,
    shared_replay: bool = False,
) -> TrainState:
    """A fresh train state of `policies` (`policies.policy_specs`; R3L's by default). Pure in `key`,
    so `jax.vmap` over seeds works.

    `vae_state` is a pretrained VAE (`vae.pretrain`) to keep frozen, or None for no VAE.
    `shared_replay`: one buffer D for both policies, held by the forward policy (Algorithm 1);
    otherwise each policy has its own (the authors' code).
    """
    by_name = {policy.name: policy for policy in policies}
    second = by_name.get("second")
    key_forward, key_second, key_rest = jax.random.split(key, 3)
    return TrainState(
        forward=make_policy_state(networks, config, replay, by_name["forward"], key_forward),
        second=None
        if second is None
        else make_policy_state(networks, config, None if shared_replay else replay, second, key_second),
        vae=vae_state,
        env_steps=counters.zero(),
        grad_steps=counters.zero(),
        key=key_rest,
    )


def make_policy_update(
    networks: Networks, config: Config, replay: Replay, spec: PolicySpec
) -> Callable[..., tuple[PolicyState, dict]]:
    """`update(policy_state, key, replay_state=None) -> (policy_state, metrics)`:
    Algorithm 1's per-env-step update of the policy `spec`, with its reward weights.

    Samples a batch from the policy's own replay (or from `replay_state`, a buffer it shares);
    computes the reward on the batch's current observations s_t with the current classifier (as
    the authors' code does, rather than storing it; with `SACConfig.n_step` = n, on s_t .. s_t+n-1
    of the same turn, summed into the n-step return); takes one RND predictor step on the batch of
    s_t; updates both running scales; takes one SAC step. The VICE classifier is trained separately
    (`vice.make_update`, n_VICE after every turn).
    A method with the frozen VAE stores each observation's latent in the replay at collection, so
    SAC reads it from the batch (`config.SACConfig.obs = latent_obs_spec(...)`) and no update runs
    the encoder.
    """
    updates = make_updates(networks, config)
    vice_reward = None if networks.vice is None else vice.make_reward(networks.vice, config)
    rnd_error = None if networks.rnd is None else rnd.make_error(networks.rnd)
    n_step, batch_size = config.sac.n_step, config.sac.batch_size

    def update(
        policy: PolicyState, key: jax.Array, replay_state: ReplayState | None = None
    ) -> tuple[PolicyState, dict]:
        key_sample, key_sac = jax.random.split(key)
        replay_state = policy.replay if replay_state is None else replay_state
        batch = replay.sample(replay_state, key_sample, batch_size, n_step)
        later = batch.pop("later", None)
        reward, after, metrics = jnp.zeros(batch_size), jnp.zeros((n_step - 1, batch_size)), {}
        extrinsic_scale, extrinsic_mean = policy.extrinsic_reward_scale, policy.extrinsic_reward_mean
        rnd_state, rnd_scale = policy.rnd, policy.rnd_reward_scale
        if spec.extrinsic_weight:
            extrinsic, extrinsic_after, extrinsic_scale, extrinsic_mean = extrinsic_rewards(
                policy, vice_reward, batch, later, config
            )
            reward, metrics["reward/extrinsic"] = reward + spec.extrinsic_weight * extrinsic, jnp.mean(extrinsic)
            if extrinsic_after is not None:
                after = after + spec.extrinsic_weight * extrinsic_after
        if policy.rnd is not None:
            intrinsic, intrinsic_after, rnd_state, rnd_scale, rnd_metrics = rnd_rewards(
                policy, updates.rnd, rnd_error, batch, later, config
            )
            reward, metrics["reward/rnd"] = reward + spec.rnd_weight * intrinsic, jnp.mean(intrinsic)
            metrics.update(rnd_metrics)
            if intrinsic_after is not None:
                after = after + spec.rnd_weight * intrinsic_after
        if later is not None:
            reward = reward + discounted_sum(after, later["valid"], config.sac.discount)
        sac_state, sac_metrics = updates.sac(policy.sac, batch, reward, key_sac)
        metrics.update(sac_metrics, **{"reward/total": jnp.mean(reward), "replay/nonfinite": any_nonfinite(batch)})
        new_policy = policy.replace(
            sac=sac_state,
            rnd=rnd_state,
            extrinsic_reward_scale=extrinsic_scale,
            rnd_reward_scale=rnd_scale,
            extrinsic_reward_mean=extrinsic_mean,
        )
        return new_policy, metrics

    return update


# With n-step returns, the steps after t (`later`, leaves [n - 1, batch, ...]) are scored as step t
# is (the classifier, the predictor before its step, the running statistics from before this
# batch), but update nothing.


def extrinsic_rewards(
    policy: PolicyState, vice_reward: Callable | None, batch: dict, later: dict | None, config: Config
) -> tuple[jax.Array, jax.Array | None, RunningScale, RunningMean | None]:
    """r_ext of the batch's s_t and of the later steps (None without them), normalised: the
    classifier's logit where the policy has one, else the true reward stored in the replay; with
    centring, less the running mean; divided by the running std. Also the updated std and mean."""
    if policy.vice is None:
        raw, raw_after = batch["reward"], None if later is None else later["reward"]
    else:
        score = functools.partial(vice_reward, policy.vice.params)
        raw, raw_after = score(batch["obs"]), None if later is None else over_steps(score, later["obs"])
    mean = policy.extrinsic_reward_mean
    if mean is not None:
        shift = mean.mean
        raw, mean = center(mean, raw, config.reward_scale_coefficient)
        raw_after = None if raw_after is None else raw_after - shift
    scale_args = {"coefficient": config.reward_scale_coefficient, "floor": config.reward_scale_floor}
    after = None if raw_after is None else normalize(policy.extrinsic_reward_scale, raw_after, **scale_args)[0]
    extrinsic, scale = normalize(policy.extrinsic_reward_scale, raw, **scale_args)
    return extrinsic, after, scale, mean


def rnd_rewards(
    policy: PolicyState, rnd_update: Callable, rnd_error: Callable, batch: dict, later: dict | None, config: Config
) -> tuple[jax.Array, jax.Array | None, rnd.RNDState, RunningScale, dict]:
    """The RND bonus of the batch's s_t and of the later steps (None without them), one predictor
    step on s_t, the updated scale and the step's metrics."""
    after = None
    if later is not None:
        params = (policy.rnd.predictor_params, policy.rnd.target_params)
        error_after = over_steps(lambda obs: rnd_error(*params, obs), later["obs"])
        after = rnd.intrinsic_reward(policy.rnd_reward_scale, error_after, config)[0]
    rnd_state, error, metrics = rnd_update(policy.rnd, batch["obs"])
    intrinsic, scale = rnd.intrinsic_reward(policy.rnd_reward_scale, error, config)
    return intrinsic, after, rnd_state, scale, metrics


def over_steps(score: Callable[[Any], jax.Array], obs: Any) -> jax.Array:
    """`score` (one value per observation of a batch) of observations with leaves [steps, batch,
    ...], scored as one batch of steps x batch: [steps, batch]."""
    steps = jax.tree.leaves(obs)[0].shape[0]
    return score(jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), obs)).reshape(steps, -1)


def discounted_sum(rewards_after: jax.Array, valid: jax.Array, discount: float) -> jax.Array:
    """sum_i gamma^i r_{t+i} over the valid steps i = 1 .. n - 1 of each sample: with r_t, the
    n-step return of Sutton and Barto (Eq. 7.1) less its bootstrap term. [n - 1, batch] -> [batch]."""
    weights = discount ** jnp.arange(1, rewards_after.shape[0] + 1, dtype=rewards_after.dtype)
    return jnp.sum(jnp.where(valid, weights[:, None] * rewards_after, 0.0), axis=0)
