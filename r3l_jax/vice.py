"""VICE goal classifier (Fu et al. 2018) as used by R3L: a binary classifier on pixels whose logit
is the task reward, regularised with mixup (Zhang et al. 2018).

Positives are goal examples (label 1), negatives are images from the task policy's replay (label 0).
The reward is the classifier's logit on the current observation (paper Appendix B.1: the
-log pi(a|s) term of VICE is omitted).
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
from r3l_jax.networks import MLP, ConvTrunk, check_observation, pixels_to_signed_unit

Params = Any


class Classifier(nn.Module):
    """Pixels -> one logit: its own conv trunk, then an MLP."""

    conv_filters: tuple[int, ...]
    hidden: tuple[int, ...]

    @nn.compact
    def __call__(self, pixels: jax.Array) -> jax.Array:
        return MLP(self.hidden, 1)(ConvTrunk(self.conv_filters)(pixels))[..., 0]


@struct.dataclass
class VICEState:
    params: Params
    opt_state: optax.OptState


@dataclasses.dataclass(frozen=True)
class VICENetworks:
    classifier: Classifier
    optimizer: optax.GradientTransformation
    image_key: str


def make_networks(config: Config) -> VICENetworks:
    if config.obs.image_key is None:
        raise ValueError("VICE classifies images, but the config's ObsSpec has no image_key")
    vice = config.vice
    return VICENetworks(
        Classifier(vice.conv_filters, vice.hidden), optax.adam(vice.learning_rate), config.obs.image_key
    )


def init(networks: VICENetworks, config: Config, key: jax.Array) -> VICEState:
    params = networks.classifier.init(key, jnp.zeros((1,) + config.obs.image_shape, jnp.uint8))
    return VICEState(params, networks.optimizer.init(params))


def sigmoid_cross_entropy(logits: jax.Array, labels: jax.Array) -> jax.Array:
    """-[y log sigmoid(l) + (1 - y) log(1 - sigmoid(l))], per element, for soft labels y in [0, 1]."""
    return jax.nn.softplus(logits) - labels * logits


def mixup(images: jax.Array, labels: jax.Array, key: jax.Array, mode: str) -> tuple[jax.Array, jax.Array]:
    """x~ = lam x_i + (1 - lam) x_j, y~ likewise, lam ~ U(0, 1) = Beta(1, 1) per sample, j a permutation.

    Images are mixed in [-1, 1] float space. 'labels_only' mixes the labels and keeps the images,
    reproducing the authors' code (config.VICEConfig.mixup).
    """
    images = pixels_to_signed_unit(images)
    if mode == "none":
        return images, labels
    key_lam, key_perm = jax.random.split(key)
    lam = jax.random.uniform(key_lam, labels.shape)
    partner = jax.random.permutation(key_perm, labels.shape[0])
    mixed_labels = lam * labels + (1.0 - lam) * labels[partner]
    if mode == "labels_only":
        return images, mixed_labels
    lam_images = lam.reshape(lam.shape + (1,) * (images.ndim - 1))
    return lam_images * images + (1.0 - lam_images) * images[partner], mixed_labels


def make_losses(networks: VICENetworks, config: Config) -> Callable[..., tuple[jax.Array, Any]]:
    mode = config.vice.mixup

    def loss(params, goal_images, negative_images, key):
        """Mean sigmoid cross-entropy of the mixed batch (goal examples labelled 1, replay 0)."""
        images = jnp.concatenate([goal_images, negative_images], axis=0)
        labels = jnp.concatenate([jnp.ones(goal_images.shape[0]), jnp.zeros(negative_images.shape[0])])
        mixed_images, mixed_labels = mixup(images, labels, key, mode)
        logits = networks.classifier.apply(params, mixed_images)
        return jnp.mean(sigmoid_cross_entropy(logits, mixed_labels)), ()

    return loss


def make_update(networks: VICENetworks, config: Config) -> Callable[..., tuple[VICEState, dict]]:
    """`update(state, goal_images, negative_images, key) -> (state, metrics)`: one classifier step.

    Metrics report accuracy and mean logits on the unmixed images.
    """
    loss_fn = make_losses(networks, config)
    shape = config.obs.image_shape

    def update(state: VICEState, goal_images, negative_images, key):
        for name, images in (("goal_images", goal_images), ("negative_images", negative_images)):
            if images.shape[1:] != shape:
                raise ValueError(f"VICE {name} have shape {images.shape}, config expects (batch, {shape})")
        params, opt_state, loss, _ = gradient_step(
            loss_fn, networks.optimizer, state.params, state.opt_state, goal_images, negative_images, key
        )
        goal_logits = networks.classifier.apply(state.params, goal_images)
        negative_logits = networks.classifier.apply(state.params, negative_images)
        accuracy = 0.5 * (jnp.mean(goal_logits > 0) + jnp.mean(negative_logits < 0))
        metrics = {
            "vice/loss": loss,
            "vice/accuracy": accuracy,
            "vice/goal_logit": jnp.mean(goal_logits),
            "vice/negative_logit": jnp.mean(negative_logits),
            "vice/nonfinite": any_nonfinite(loss),
        }
        return VICEState(params, opt_state), metrics

    return update


def make_reward(networks: VICENetworks, config: Config) -> Callable[[Params, dict], jax.Array]:
    """`reward(params, obs) -> logit` of the classifier on the observation's image."""

    def reward(params: Params, obs: dict) -> jax.Array:
        check_observation(config.obs, obs)
        return networks.classifier.apply(params, obs[networks.image_key])

    return reward


def roc_auc(positive_scores: jax.Array, negative_scores: jax.Array) -> jax.Array:
    """Area under the ROC curve: P(score of a positive > score of a negative), ties counting half."""
    diff = positive_scores[:, None] - negative_scores[None, :]
    return jnp.mean((diff > 0) + 0.5 * (diff == 0))
