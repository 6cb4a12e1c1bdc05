"""Flax modules shared by the learners: conv trunks, the observation encoder, MLPs, actor, critics.

All modules take batched inputs (leading axes first). Images are uint8 HxWx3 and are rescaled to
[-1, 1] inside the trunk; float images are taken as already rescaled (mixup feeds those).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from r3l_jax.config import ObsSpec

Observation = Mapping[str, jax.Array]


def pixels_to_signed_unit(pixels: jax.Array) -> jax.Array:
    """uint8 [0, 255] -> float32 [-1, 1]; float input is returned as float32 unchanged."""
    if pixels.dtype == jnp.uint8:
        return pixels.astype(jnp.float32) / 127.5 - 1.0
    return pixels.astype(jnp.float32)


def check_observation(spec: ObsSpec, obs: Observation) -> None:
    """Raise one ValueError naming every key or trailing shape that disagrees with `spec`.

    Shapes are static, so under jit this fires at trace time, before anything runs.
    """
    problems = [f"missing key {k!r}" for k in spec.keys if k not in obs]
    expected = dict(spec.vector_dims)
    if spec.image_key is not None:
        expected[spec.image_key] = spec.image_shape
    for name, want in expected.items():
        if name not in obs:
            continue
        want = (want,) if isinstance(want, int) else tuple(want)
        got = tuple(obs[name].shape[obs[name].ndim - len(want) :])
        if obs[name].ndim < len(want) or got != want:
            problems.append(f"{name!r} has shape {tuple(obs[name].shape)}, config expects (..., {want})")
    if problems:
        present = {k: tuple(v.shape) for k, v in obs.items()}
        raise ValueError(
            "observation does not match the config's ObsSpec: " + "; ".join(problems) + f". Got {present}."
        )


class ConvTrunk(nn.Module):
    """3x3 stride-2 SAME convs with LeakyReLU, no pooling, flattened (the paper's conv encoders)."""

    filters: Sequence[int]

    @nn.compact
    def __call__(self, pixels: jax.Array) -> jax.Array:
        x = pixels_to_signed_unit(pixels)
        for features in self.filters:
            x = nn.leaky_relu(nn.Conv(features, (3, 3), strides=(2, 2), padding="SAME")(x))
        return x.reshape(x.shape[:-3] + (-1,))


class MLP(nn.Module):
    """ReLU hidden layers, linear output."""

    hidden: Sequence[int]
    out_dim: int
    kernel_init: Callable = nn.linear.default_kernel_init

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.relu(nn.Dense(width, kernel_init=self.kernel_init)(x))
        return nn.Dense(self.out_dim, kernel_init=self.kernel_init)(x)


class ObservationEncoder(nn.Module):
    """Image through a conv trunk (if the spec has one), then the vectors concatenated after it."""

    spec: ObsSpec
    conv_filters: Sequence[int]

    @nn.compact
    def __call__(self, obs: Observation) -> jax.Array:
        check_observation(self.spec, obs)
        parts = [obs[name].astype(jnp.float32) for name, _ in self.spec.vector_dims]
        if self.spec.image_key is not None:
            parts.insert(0, ConvTrunk(self.conv_filters)(obs[self.spec.image_key]))
        return jnp.concatenate(parts, axis=-1)


class TanhGaussianActor(nn.Module):
    """Features -> (mean, log_std) of a Gaussian whose samples are squashed by tanh."""

    hidden: Sequence[int]
    action_dim: int
    log_std_min: float
    log_std_max: float

    @nn.compact
    def __call__(self, features: jax.Array) -> tuple[jax.Array, jax.Array]:
        mean, log_std = jnp.split(MLP(self.hidden, 2 * self.action_dim)(features), 2, axis=-1)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)


class QEnsemble(nn.Module):
    """`num_critics` independent Q heads as one vmapped module: (features, action) -> [num_critics, ...]."""

    hidden: Sequence[int]
    num_critics: int

    @nn.compact
    def __call__(self, features: jax.Array, action: jax.Array) -> jax.Array:
        heads = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num_critics,
        )(self.hidden, 1)
        return heads(jnp.concatenate([features, action], axis=-1))[..., 0]


class Critic(nn.Module):
    """Encoder plus twin Q heads. The encoder belongs to the critic (see `r3l_jax.sac`)."""

    spec: ObsSpec
    conv_filters: Sequence[int]
    hidden: Sequence[int]
    num_critics: int

    def setup(self):
        self.encoder = ObservationEncoder(self.spec, self.conv_filters)
        self.heads = QEnsemble(self.hidden, self.num_critics)

    def __call__(self, obs: Observation, action: jax.Array) -> jax.Array:
        return self.heads(self.encoder(obs), action)

    def encode(self, obs: Observation) -> jax.Array:
        return self.encoder(obs)

    def q_from_features(self, features: jax.Array, action: jax.Array) -> jax.Array:
        return self.heads(features, action)


def example_observation(spec: ObsSpec, batch_shape: tuple[int, ...] = (1,)) -> dict[str, jax.Array]:
    """Zeros shaped and typed as the spec says (for init and shape-only tracing)."""
    obs = {name: jnp.zeros(batch_shape + (dim,), jnp.float32) for name, dim in spec.vector_dims}
    if spec.image_key is not None:
        obs[spec.image_key] = jnp.zeros(batch_shape + spec.image_shape, jnp.uint8)
    return obs
