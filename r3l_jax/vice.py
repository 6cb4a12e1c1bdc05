"""VICE goal classifier (Fu et al. 2018) as used by R3L: a binary classifier whose logit is the
task reward, regularised with mixup (Zhang et al. 2018).

With an image in the config's ObsSpec, the classifier sees that image only (the authors' classifier
saw pixels only); without one (the state-observation ablation), it sees the spec's vectors,
concatenated. Its inputs are observation dicts holding at least those keys; other keys are ignored.
Positives are goal examples (label 1), negatives are observations from the task policy's replay
(label 0). The reward is the classifier's logit on the current observation (paper Appendix B.1:
the -log pi(a|s) term of VICE is omitted).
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

from r3l_jax.config import Config, ConvSpec, ObsSpec
from r3l_jax.gradients import any_nonfinite, gradient_step
from r3l_jax.networks import (
    MLP,
    ConvTrunk,
    Observation,
    check_observation,
    example_observation,
    pixels_to_signed_unit,
)

Params = Any


def classifier_spec(obs: ObsSpec) -> ObsSpec:
    """What the classifier reads of `obs`: its image alone, or, without an image, its vectors."""
    if obs.image_key is not None:
        return ObsSpec(obs.image_key, obs.image_shape, ())
    if not obs.vector_dims:
        raise ValueError("VICE needs an image or vectors to classify, but the ObsSpec has neither")
    return obs


class Classifier(nn.Module):
    """Observation -> one logit: a conv trunk on the image, or the vectors concatenated; then an MLP."""

    spec: ObsSpec  # a `classifier_spec`
    conv_filters: tuple[int, ...]
    hidden: tuple[int, ...]
    conv: ConvSpec = ConvSpec()

    @nn.compact
    def __call__(self, obs: Observation) -> jax.Array:
        if self.spec.image_key is not None:
            features = ConvTrunk(self.conv_filters, self.conv)(obs[self.spec.image_key])
        else:
            features = jnp.concatenate([obs[name].astype(jnp.float32) for name, _ in self.spec.vector_dims], -1)
        return MLP(self.hidden, 1)(features)[..., 0]


@struct.dataclass
class VICEState:
    params: Params
    opt_state: optax.OptState


@dataclasses.dataclass(frozen=True)
class VICENetworks:
    classifier: Classifier
    optimizer: optax.GradientTransformation

    @property
    def spec(self) -> ObsSpec:
        return self.classifier.spec


def make_networks(config: Config) -> VICENetworks:
    vice = config.vice
    classifier = Classifier(classifier_spec(config.vice_obs), vice.conv_filters, vice.hidden, config.conv)
    return VICENetworks(classifier, optax.adam(vice.learning_rate))


def init(networks: VICENetworks, config: Config, key: jax.Array) -> VICEState:
    params = networks.classifier.init(key, example_observation(networks.spec))
    return VICEState(params, networks.optimizer.init(params))


def classifier_inputs(spec: ObsSpec, obs: Observation) -> dict[str, jax.Array]:
    """The keys of `obs` the classifier reads, checked against `spec` (any leading batch axes)."""
    check_observation(spec, obs)
    return {name: obs[name] for name in spec.keys}


def _batch_of_inputs(spec: ObsSpec, obs: Observation, name: str) -> dict[str, jax.Array]:
    """`classifier_inputs`, each with exactly one batch axis, the same for all."""
    inputs = classifier_inputs(spec, obs)
    trailing = {key: x.ndim for key, x in example_observation(spec, ()).items()}
    batch_shapes = {x.shape[: x.ndim - trailing[key]] for key, x in inputs.items()}
    if len(batch_shapes) != 1 or len(next(iter(batch_shapes))) != 1:
        shapes = {key: tuple(x.shape) for key, x in inputs.items()}
        raise ValueError(f"VICE {name} need one batch axis shared by every key, got {shapes}")
    return inputs


def batch_size(inputs: Observation) -> int:
    return next(iter(inputs.values())).shape[0]


def mixup(inputs: Observation, labels: jax.Array, key: jax.Array, mode: str) -> tuple[dict, jax.Array]:
    """x~ = lam x_i + (1 - lam) x_j, y~ likewise, lam ~ U(0, 1) = Beta(1, 1) per sample, j a permutation.

    Every leaf of `inputs` is mixed with the same lam and partner, in float: uint8 images in
    [-1, 1], vectors as they are. 'labels_only' mixes the labels and keeps the inputs, reproducing
    the authors' code (config.VICEConfig.mixup).
    """
    inputs = {name: pixels_to_signed_unit(x) for name, x in inputs.items()}
    if mode == "none":
        return inputs, labels
    key_lam, key_perm = jax.random.split(key)
    lam = jax.random.uniform(key_lam, labels.shape)
    partner = jax.random.permutation(key_perm, labels.shape[0])
    mixed_labels = lam * labels + (1.0 - lam) * labels[partner]
    if mode == "labels_only":
        return inputs, mixed_labels

    def mix(x):
        lam_x = lam.reshape(lam.shape + (1,) * (x.ndim - 1))
        return lam_x * x + (1.0 - lam_x) * x[partner]

    return {name: mix(x) for name, x in inputs.items()}, mixed_labels


def make_losses(networks: VICENetworks, config: Config) -> Callable[..., tuple[jax.Array, Any]]:
    mode = config.vice.mixup

    def loss(params, goal_inputs, negative_inputs, key):
        """Mean sigmoid cross-entropy of the mixed batch (goal examples labelled 1, replay 0).

        Both arguments are `classifier_inputs` with one batch axis."""
        inputs = jax.tree.map(lambda goal, negative: jnp.concatenate([goal, negative]), goal_inputs, negative_inputs)
        labels = jnp.concatenate([jnp.ones(batch_size(goal_inputs)), jnp.zeros(batch_size(negative_inputs))])
        mixed_inputs, mixed_labels = mixup(inputs, labels, key, mode)
        logits = networks.classifier.apply(params, mixed_inputs)
        return jnp.mean(optax.sigmoid_binary_cross_entropy(logits, mixed_labels)), ()

    return loss


def make_update(networks: VICENetworks, config: Config) -> Callable[..., tuple[VICEState, dict]]:
    """`update(state, goal_obs, negative_obs, key) -> (state, metrics)`: one classifier step.

    `goal_obs` and `negative_obs` are observation dicts with one batch axis, holding at least the
    classifier's keys (`classifier_spec(config.vice_obs).keys`). Metrics report accuracy and mean logits
    on the unmixed inputs.
    """
    loss_fn = make_losses(networks, config)

    def update(state: VICEState, goal_obs: Observation, negative_obs: Observation, key: jax.Array):
        goal = _batch_of_inputs(networks.spec, goal_obs, "goal_obs")
        negative = _batch_of_inputs(networks.spec, negative_obs, "negative_obs")
        params, opt_state, loss, _ = gradient_step(
            loss_fn, networks.optimizer, state.params, state.opt_state, goal, negative, key
        )
        goal_logits = networks.classifier.apply(state.params, goal)
        negative_logits = networks.classifier.apply(state.params, negative)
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


def make_reward(networks: VICENetworks, config: Config) -> Callable[[Params, Observation], jax.Array]:
    """`reward(params, obs) -> logit` of the classifier on the observation (any leading batch axes)."""

    def reward(params: Params, obs: Observation) -> jax.Array:
        return networks.classifier.apply(params, classifier_inputs(networks.spec, obs))

    return reward


def roc_auc(positive_scores: jax.Array, negative_scores: jax.Array) -> jax.Array:
    """Area under the ROC curve: P(score of a positive > score of a negative), ties counting half."""
    diff = positive_scores[:, None] - negative_scores[None, :]
    return jnp.mean((diff > 0) + 0.5 * (diff == 0))
