"""Random network distillation (Burda et al. 2018): the novelty that drives R3L's perturbation
controller (and a bonus for the task policy).

A frozen, randomly initialised target network f and a trained predictor f^ map an observation to a
512-d embedding; the error e(s) = mean_k (f^_k(s) - f_k(s))^2 is high on states unlike those the
predictor was trained on. The intrinsic reward is e(s) divided by a running estimate of its
standard deviation (`r3l_jax.running_stats`, `RNDConfig.normalization`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from r3l_jax.config import Config
from r3l_jax.gradients import any_nonfinite, gradient_step
from r3l_jax.networks import MLP, Observation, ObservationEncoder, example_observation
from r3l_jax.running_stats import RunningScale, normalize

Params = Any


class EmbeddingNet(nn.Module):
    """Observation encoder (conv (16, 32, 64) on pixels, vectors concatenated) then an MLP."""

    encoder: ObservationEncoder
    hidden: tuple[int, ...]
    embedding_dim: int

    @nn.compact
    def __call__(self, obs: Observation) -> jax.Array:
        return MLP(self.hidden, self.embedding_dim)(self.encoder(obs))


@struct.dataclass
class RNDState:
    predictor_params: Params
    target_params: Params
    opt_state: optax.OptState


@dataclasses.dataclass(frozen=True)
class RNDNetworks:
    net: EmbeddingNet
    optimizer: optax.GradientTransformation


def make_networks(config: Config) -> RNDNetworks:
    rnd = config.rnd
    encoder = ObservationEncoder(config.rnd_obs, rnd.conv_filters, config.conv)
    net = EmbeddingNet(encoder, rnd.hidden, rnd.embedding_dim)
    return RNDNetworks(net, optax.adam(rnd.learning_rate))


def redraw_normal(params: Params, key: jax.Array, std: float) -> Params:
    """Every leaf, biases included, redrawn from N(0, std^2): the authors' target initialisation."""
    leaves, treedef = jax.tree.flatten(params)
    keys = jax.random.split(key, len(leaves))
    return treedef.unflatten([std * jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves, strict=True)])


def init(networks: RNDNetworks, config: Config, key: jax.Array) -> RNDState:
    key_predictor, key_target, key_redraw = jax.random.split(key, 3)
    obs = example_observation(config.rnd_obs)
    predictor_params = networks.net.init(key_predictor, obs)
    target_params = redraw_normal(networks.net.init(key_target, obs), key_redraw, config.rnd.target_init_std)
    return RNDState(predictor_params, target_params, networks.optimizer.init(predictor_params))


def make_error(networks: RNDNetworks) -> Callable[[Params, Params, Observation], jax.Array]:
    """`error(predictor_params, target_params, obs) -> e(s)`, one scalar per observation."""

    def error(predictor_params, target_params, obs):
        target = jax.lax.stop_gradient(networks.net.apply(target_params, obs))
        return jnp.mean(jnp.square(networks.net.apply(predictor_params, obs) - target), axis=-1)

    return error


def make_losses(networks: RNDNetworks) -> Callable[..., tuple[jax.Array, Any]]:
    error_fn = make_error(networks)

    def loss(predictor_params, target_params, obs):
        """Predictor loss: the batch mean of e(s); its per-sample values are returned for the reward."""
        error = error_fn(predictor_params, target_params, obs)
        return jnp.mean(error), jax.lax.stop_gradient(error)

    return loss


def make_update(networks: RNDNetworks, config: Config) -> Callable[..., tuple[RNDState, jax.Array, dict]]:
    """`update(state, obs) -> (state, error, metrics)`: one predictor step on the policy's batch.

    `error` is e(s) of the batch under the parameters before the step, ready for `intrinsic_reward`
    (the authors' code computes the reward and the predictor step on the same batch).
    """
    loss_fn = make_losses(networks)

    def update(state: RNDState, obs: Observation):
        params, opt_state, loss, error = gradient_step(
            loss_fn, networks.optimizer, state.predictor_params, state.opt_state, state.target_params, obs
        )
        metrics = {"rnd/loss": loss, "rnd/error_max": jnp.max(error), "rnd/nonfinite": any_nonfinite(loss)}
        return RNDState(params, state.target_params, opt_state), error, metrics

    return update


def intrinsic_reward(stats: RunningScale, error: jax.Array, config: Config) -> tuple[jax.Array, RunningScale]:
    """r_RND = e(s) / s_RND, then the running scale is updated (`RNDConfig.normalization`)."""
    authors = config.rnd.normalization == "authors"
    return normalize(
        stats,
        error,
        coefficient=config.reward_scale_coefficient,
        floor=config.reward_scale_floor,
        of_normalized=authors,
        clip=(0.0, config.rnd.reward_clip) if authors else None,
    )
