"""Soft actor-critic with twin critics and automatic temperature (Haarnoja et al. 2018b,
"Soft Actor-Critic Algorithms and Applications"), as pure functions over `SACState`.

Encoder sharing (pixel observations trained end to end): the conv encoder is part of the critic
and is trained by the critic loss only. The actor reads the critic's features through
`stop_gradient`, as in SAC-AE and DrQ; the target critic has its own Polyak-averaged copy of the
encoder. With latent or state observations the "encoder" is only the concatenation of vectors.
To save one conv pass per update, the actor loss uses the features computed in the critic step
(before that step's parameter change) together with the updated Q heads.

Temperature convention: the loss is Eq. 18, J(alpha) = E[-alpha (log pi(a|s) + target_entropy)],
with alpha = exp(log_alpha), differentiated with respect to log_alpha, and the bracket held
constant (stop_gradient). Its gradient is -alpha (log pi + target_entropy): when the policy's
entropy is below the target (log pi > -target_entropy), the gradient is negative, so a descent
step raises alpha; when the entropy is above the target, alpha falls.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from r3l_jax.config import Config
from r3l_jax.gradients import any_nonfinite, gradient_step
from r3l_jax.networks import Critic, Observation, TanhGaussianActor, example_observation

Params = Any


@struct.dataclass
class SACState:
    actor_params: Params
    critic_params: Params
    target_critic_params: Params
    log_alpha: jax.Array
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    alpha_opt_state: optax.OptState


@dataclasses.dataclass(frozen=True)
class SACNetworks:
    actor: TanhGaussianActor
    critic: Critic
    optimizer: optax.GradientTransformation
    target_entropy: float


class SACLosses(NamedTuple):
    critic: Callable[..., tuple[jax.Array, Any]]
    actor: Callable[..., tuple[jax.Array, Any]]
    alpha: Callable[..., tuple[jax.Array, Any]]


def make_networks(config: Config) -> SACNetworks:
    """Actor, twin critic (with the encoder) and the shared Adam optimizer, sized by `config`."""
    sac = config.sac
    actor = TanhGaussianActor(sac.hidden, config.action_dim, sac.log_std_min, sac.log_std_max)
    critic = Critic(config.sac_obs, sac.conv_filters, sac.hidden, sac.num_critics, config.conv, sac.critic_layer_norm)
    target_entropy = -float(config.action_dim) if sac.target_entropy is None else sac.target_entropy
    return SACNetworks(actor, critic, optax.adam(sac.learning_rate), target_entropy)


def init(networks: SACNetworks, config: Config, key: jax.Array) -> SACState:
    """Fresh parameters; the target critic starts as a copy of the critic; alpha = initial_alpha."""
    key_actor, key_critic = jax.random.split(key)
    obs = example_observation(config.sac_obs)
    action = jnp.zeros((1, config.action_dim))
    critic_params = networks.critic.init(key_critic, obs, action)
    features = networks.critic.apply(critic_params, obs, method=Critic.encode)
    actor_params = networks.actor.init(key_actor, features)
    log_alpha = jnp.asarray(math.log(config.sac.initial_alpha), jnp.float32)
    return SACState(
        actor_params=actor_params,
        critic_params=critic_params,
        # A copy, not an alias: a donated state must not hold one buffer twice.
        target_critic_params=jax.tree.map(jnp.copy, critic_params),
        log_alpha=log_alpha,
        actor_opt_state=networks.optimizer.init(actor_params),
        critic_opt_state=networks.optimizer.init(critic_params),
        alpha_opt_state=networks.optimizer.init(log_alpha),
    )


def tanh_gaussian_log_prob(mean: jax.Array, log_std: jax.Array, pre_tanh: jax.Array) -> jax.Array:
    """log pi(tanh(u)) = log N(u; mean, std) - sum log(1 - tanh(u)^2)  (SAC paper, Eq. 21).

    The Jacobian term is written as 2 (log 2 - u - softplus(-2u)), exact and stable for large |u|.
    """
    normal = -0.5 * jnp.square((pre_tanh - mean) / jnp.exp(log_std)) - log_std - 0.5 * jnp.log(2 * jnp.pi)
    log_det = 2.0 * (jnp.log(2.0) - pre_tanh - jax.nn.softplus(-2.0 * pre_tanh))
    return jnp.sum(normal - log_det, axis=-1)


def sample_tanh_gaussian(mean: jax.Array, log_std: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Reparameterised sample a = tanh(mean + std * eps) and its log-probability."""
    pre_tanh = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    return jnp.tanh(pre_tanh), tanh_gaussian_log_prob(mean, log_std, pre_tanh)


def soft_q_target(
    reward: jax.Array, discount: float | jax.Array, next_q: jax.Array, alpha: jax.Array, next_log_prob: jax.Array
) -> jax.Array:
    """y = r + gamma (min_i Q'_i(s', a') - alpha log pi(a'|s'))  (Eqs. 3 and 5, twin-Q minimum).

    R3L's tasks never terminate (reset-free), so every target bootstraps, as in the authors' code.
    """
    return reward + discount * (jnp.min(next_q, axis=0) - alpha * next_log_prob)


def concat_batches(a: Observation, b: Observation) -> dict[str, jax.Array]:
    return {k: jnp.concatenate([a[k], b[k]], axis=0) for k in a}


def make_losses(networks: SACNetworks, config: Config) -> SACLosses:
    """The three SAC losses, each a function of its own parameters first."""
    actor, critic, discount = networks.actor, networks.critic, config.sac.discount

    def critic_loss(critic_params, target_critic_params, actor_params, alpha, batch, reward, key):
        """J_Q = 0.5 E[(Q_i(s, a) - y)^2] summed over the twin critics (Eq. 5). With 'steps' k in
        the batch, `reward` is a k-step return and the target bootstraps with gamma^k."""
        batch_size = batch["action"].shape[0]
        bootstrap = discount ** batch["steps"] if "steps" in batch else discount
        features = critic.apply(critic_params, concat_batches(batch["obs"], batch["next_obs"]), method=Critic.encode)
        obs_features, next_features = features[:batch_size], jax.lax.stop_gradient(features[batch_size:])
        next_action, next_log_prob = sample_tanh_gaussian(*actor.apply(actor_params, next_features), key)
        next_q = critic.apply(target_critic_params, batch["next_obs"], next_action)
        target = jax.lax.stop_gradient(soft_q_target(reward, bootstrap, next_q, alpha, next_log_prob))
        q = critic.apply(critic_params, obs_features, batch["action"], method=Critic.q_from_features)
        loss = 0.5 * jnp.sum(jnp.mean(jnp.square(q - target), axis=-1))
        return loss, (jax.lax.stop_gradient(obs_features), jnp.mean(q), jnp.mean(target))

    def actor_loss(actor_params, critic_params, alpha, features, key):
        """J_pi = E[alpha log pi(a~|s) - min_i Q_i(s, a~)], a~ reparameterised (Eq. 7 / 12)."""
        action, log_prob = sample_tanh_gaussian(*actor.apply(actor_params, features), key)
        q = critic.apply(critic_params, features, action, method=Critic.q_from_features)
        return jnp.mean(alpha * log_prob - jnp.min(q, axis=0)), log_prob

    def alpha_loss(log_alpha, log_prob):
        """J(alpha) = E[-alpha (log pi + target_entropy)] w.r.t. log_alpha (Eq. 18; module docstring)."""
        bracket = jax.lax.stop_gradient(log_prob + networks.target_entropy)
        return -jnp.exp(log_alpha) * jnp.mean(bracket), ()

    return SACLosses(critic_loss, actor_loss, alpha_loss)


def make_update(networks: SACNetworks, config: Config) -> Callable[..., tuple[SACState, dict]]:
    """`update(state, batch, reward, key) -> (state, metrics)`: one critic, actor, alpha and target step.

    `batch` holds 'obs', 'action' and 'next_obs'; `reward` is [batch], computed by the caller
    (VICE logit, RND bonus or a true reward), so one update serves every method.
    """
    losses, optimizer, tau = make_losses(networks, config), networks.optimizer, config.sac.tau

    def update(state: SACState, batch: dict, reward: jax.Array, key: jax.Array) -> tuple[SACState, dict]:
        key_critic, key_actor = jax.random.split(key)
        alpha = jnp.exp(state.log_alpha)
        critic_params, critic_opt_state, critic_loss, (features, q_mean, target_mean) = gradient_step(
            losses.critic,
            optimizer,
            state.critic_params,
            state.critic_opt_state,
            state.target_critic_params,
            state.actor_params,
            alpha,
            batch,
            reward,
            key_critic,
        )
        actor_params, actor_opt_state, actor_loss, log_prob = gradient_step(
            losses.actor,
            optimizer,
            state.actor_params,
            state.actor_opt_state,
            critic_params,
            alpha,
            features,
            key_actor,
        )
        log_alpha, alpha_opt_state, alpha_loss, _ = gradient_step(
            losses.alpha, optimizer, state.log_alpha, state.alpha_opt_state, log_prob
        )
        new_state = SACState(
            actor_params=actor_params,
            critic_params=critic_params,
            # Polyak averaging: target <- tau online + (1 - tau) target.
            target_critic_params=optax.incremental_update(critic_params, state.target_critic_params, tau),
            log_alpha=log_alpha,
            actor_opt_state=actor_opt_state,
            critic_opt_state=critic_opt_state,
            alpha_opt_state=alpha_opt_state,
        )
        metrics = {
            "sac/critic_loss": critic_loss,
            "sac/actor_loss": actor_loss,
            "sac/alpha_loss": alpha_loss,
            "sac/alpha": alpha,
            "sac/entropy": -jnp.mean(log_prob),
            "sac/q": q_mean,
            "sac/target_q": target_mean,
            "sac/nonfinite": any_nonfinite((batch, reward, critic_loss, actor_loss)),
        }
        return new_state, metrics

    return update


def act(
    networks: SACNetworks, state: SACState, obs: Observation, key: jax.Array, deterministic: bool = False
) -> jax.Array:
    """An action for each observation: tanh(mean) if deterministic, else a sample."""
    features = networks.critic.apply(state.critic_params, obs, method=Critic.encode)
    mean, log_std = networks.actor.apply(state.actor_params, features)
    if deterministic:
        return jnp.tanh(mean)
    return sample_tanh_gaussian(mean, log_std, key)[0]
