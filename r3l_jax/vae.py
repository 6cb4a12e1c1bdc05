"""beta-VAE (Kingma & Welling 2013; Higgins et al. 2017) whose frozen encoder mean is the
representation R3L's actor and critic use.

Loss (paper Appendix B.3): the negative ELBO
    L = E_q(z|x)[-log p(x|z)] + beta KL(q(z|x) || N(0, I)),
with one reparameterised sample of z and the KL in closed form (the authors' code used the
single-sample estimate of the KL; the closed form has the same expectation and less variance).
The likelihood is Bernoulli by default (sigmoid cross-entropy against pixels in [0, 1], as the
authors'), or Gaussian with a fixed std (`VAEConfig.likelihood`). Unlike the authors' code, no
LeakyReLU is applied to the decoder's output logits.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from r3l_jax import run_log
from r3l_jax.config import Config, ConvSpec
from r3l_jax.gradients import any_nonfinite, gradient_step
from r3l_jax.networks import ConvTrunk, conv3x3, depth_to_space, pixels_to_signed_unit

Params = Any


class SubpixelUpsample(nn.Module):
    """x2 upsampling: a 3x3 conv to 4x `features` channels, then depth-to-space."""

    features: int
    conv: ConvSpec = ConvSpec()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return depth_to_space(conv3x3(4 * self.features, 1, self.conv, name="Conv_0")(x))


def upsampling_layer(features: int, mode: str, conv: ConvSpec) -> nn.Module:
    """x2 upsampling with `features` output channels (`VAEConfig.upsampling`).

    'transpose' is the bare transposed conv, not wrapped, so its parameters keep their place.
    """
    if mode == "transpose":
        return conv3x3(features, 2, conv, transposed=True)
    return SubpixelUpsample(features, conv)


def spatial_soft_argmax(features: jax.Array) -> jax.Array:
    """[..., H, W, C] -> [..., 2C]: per channel, the expected (x, y) in [-1, 1] under a softmax
    over its map."""
    height, width, channels = features.shape[-3:]
    weights = jax.nn.softmax(features.reshape(features.shape[:-3] + (height * width, channels)), axis=-2)
    ys, xs = jnp.meshgrid(jnp.linspace(-1.0, 1.0, height), jnp.linspace(-1.0, 1.0, width), indexing="ij")
    grid = jnp.stack([xs.ravel(), ys.ravel()], axis=-1)
    return jnp.einsum("...pc,pd->...cd", weights, grid).reshape(features.shape[:-3] + (2 * channels,))


class KeypointTrunk(nn.Module):
    """The deep spatial autoencoder's encoder (Finn et al. 2016): the convs of `ConvTrunk`, only the
    first at stride 2, then each channel's spatial soft-argmax at half the image's resolution, with
    a learned temperature. Where each channel fires becomes a feature, so the positions of the
    object's parts, and the differences that give its yaw, are linear in the code."""

    filters: tuple[int, ...]
    conv: ConvSpec = ConvSpec()

    @nn.compact
    def __call__(self, pixels: jax.Array) -> jax.Array:
        x = pixels_to_signed_unit(pixels)
        for i, features in enumerate(self.filters):
            x = conv3x3(features, 2 if i == 0 else 1, self.conv, name=f"Conv_{i}")(x)
            if i < len(self.filters) - 1:
                x = nn.leaky_relu(x)
        log_temperature = self.param("log_temperature", nn.initializers.zeros_init(), ())
        return spatial_soft_argmax(x * jnp.exp(-log_temperature))


ENCODER_TRUNKS = {"flatten": ConvTrunk, "keypoints": KeypointTrunk}  # VAEConfig.encoder_head


class VAE(nn.Module):
    """Conv encoder -> (mean, log-variance); dense + x2 upsampling layers -> per-pixel logits."""

    conv_filters: tuple[int, ...]
    deconv_filters: tuple[int, ...]
    latent_dim: int
    image_shape: tuple[int, int, int]
    upsampling: str = "transpose"
    encoder_head: str = "flatten"
    conv: ConvSpec = ConvSpec()

    def setup(self):
        self.trunk = ENCODER_TRUNKS[self.encoder_head](self.conv_filters, self.conv)
        self.to_moments = nn.Dense(2 * self.latent_dim)
        downsample = 2 ** len(self.deconv_filters)
        self.base_shape = (
            self.image_shape[0] // downsample,
            self.image_shape[1] // downsample,
            self.conv_filters[-1],
        )
        self.from_latent = nn.Dense(int(np.prod(self.base_shape)))
        self.deconvs = [upsampling_layer(f, self.upsampling, self.conv) for f in self.deconv_filters]
        self.to_logits = conv3x3(self.image_shape[-1], 1, self.conv)

    def encode(self, pixels: jax.Array) -> tuple[jax.Array, jax.Array]:
        mean, log_var = jnp.split(self.to_moments(self.trunk(pixels)), 2, axis=-1)
        return mean, log_var

    def decode(self, z: jax.Array) -> jax.Array:
        x = nn.leaky_relu(self.from_latent(z)).reshape(z.shape[:-1] + self.base_shape)
        for deconv in self.deconvs:
            x = nn.leaky_relu(deconv(x))
        return self.to_logits(x)

    def __call__(self, pixels: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        mean, log_var = self.encode(pixels)
        z = mean + jnp.exp(0.5 * log_var) * jax.random.normal(key, mean.shape)
        return self.decode(z), mean, log_var


@struct.dataclass
class VAEState:
    params: Params
    opt_state: optax.OptState


@dataclasses.dataclass(frozen=True)
class VAENetworks:
    vae: VAE
    optimizer: optax.GradientTransformation


def make_networks(config: Config) -> VAENetworks:
    vae = config.vae
    if config.obs.image_key is None:
        raise ValueError("the VAE encodes images, but the config's ObsSpec has no image_key")
    shape = config.obs.image_shape
    if vae.encoder_head not in ENCODER_TRUNKS:
        raise ValueError(f"VAE encoder_head must be one of {sorted(ENCODER_TRUNKS)}, got {vae.encoder_head!r}")
    if shape[0] % 2 ** len(vae.deconv_filters) or shape[1] % 2 ** len(vae.deconv_filters):
        raise ValueError(f"VAE needs image sides divisible by {2 ** len(vae.deconv_filters)}, got {shape}")
    net = VAE(
        vae.conv_filters, vae.deconv_filters, vae.latent_dim, shape, vae.upsampling, vae.encoder_head, config.conv
    )
    return VAENetworks(net, optax.adam(vae.learning_rate))


@functools.partial(jax.jit, static_argnums=0)
def init(networks: VAENetworks, key: jax.Array) -> VAEState:
    """Fresh parameters and optimizer state, as one compiled program per `networks` (run op by op,
    the initialisers compile a program per layer shape: seconds on a CPU)."""
    key_params, key_sample = jax.random.split(key)
    params = networks.vae.init(key_params, jnp.zeros((1,) + networks.vae.image_shape, jnp.uint8), key_sample)
    return VAEState(params, networks.optimizer.init(params))


def gaussian_kl(mean: jax.Array, log_var: jax.Array) -> jax.Array:
    """KL(N(mean, exp(log_var)) || N(0, I)) = 0.5 sum(mean^2 + exp(log_var) - 1 - log_var)."""
    return 0.5 * jnp.sum(jnp.square(mean) + jnp.exp(log_var) - 1.0 - log_var, axis=-1)


def reconstruction_nll(logits: jax.Array, pixels: jax.Array, likelihood: str, gaussian_std: float) -> jax.Array:
    """-log p(x|z) summed over pixels; x = pixels / 255 in [0, 1]."""
    target = pixels.astype(jnp.float32) / 255.0
    if likelihood == "bernoulli":
        nll = optax.sigmoid_binary_cross_entropy(logits, target)
    else:
        std = gaussian_std
        nll = 0.5 * jnp.square((jax.nn.sigmoid(logits) - target) / std) + jnp.log(std) + 0.5 * jnp.log(2 * jnp.pi)
    return jnp.sum(nll, axis=(-3, -2, -1))


def make_losses(networks: VAENetworks, config: Config) -> Callable[..., tuple[jax.Array, Any]]:
    vae = config.vae

    def loss(params, pixels, key):
        """Negative ELBO, batch mean: reconstruction NLL + beta KL (module docstring)."""
        logits, mean, log_var = networks.vae.apply(params, pixels, key)
        nll = reconstruction_nll(logits, pixels, vae.likelihood, vae.gaussian_std)
        kl = gaussian_kl(mean, log_var)
        return jnp.mean(nll + vae.beta * kl), (jnp.mean(nll), jnp.mean(kl))

    return loss


def make_update(networks: VAENetworks, config: Config) -> Callable[..., tuple[VAEState, dict]]:
    """`update(state, pixels, key) -> (state, metrics)`: one ELBO step on a batch of uint8 images."""
    loss_fn = make_losses(networks, config)
    shape = networks.vae.image_shape

    def update(state: VAEState, pixels: jax.Array, key: jax.Array):
        if pixels.shape[1:] != shape:
            raise ValueError(f"VAE images have shape {pixels.shape}, config expects (batch, {shape})")
        params, opt_state, loss, (nll, kl) = gradient_step(
            loss_fn, networks.optimizer, state.params, state.opt_state, pixels, key
        )
        metrics = {
            "vae/loss": loss,
            "vae/reconstruction": nll,
            "vae/kl": kl,
            "vae/nonfinite": any_nonfinite(loss),
        }
        return VAEState(params, opt_state), metrics

    return update


def encode(networks: VAENetworks, params: Params, pixels: jax.Array) -> jax.Array:
    """The latent mean: the frozen representation (no sampling)."""
    return networks.vae.apply(params, pixels, method=VAE.encode)[0]


LOSS_EVERY = 100  # pretraining steps per loss shown on its bar


def pretrain(
    networks: VAENetworks,
    config: Config,
    state: VAEState,
    images: jax.Array,
    key: jax.Array,
    num_steps: int,
    progress: bool = False,
) -> tuple[VAEState, dict[str, np.ndarray]]:
    """Train on a fixed set of random-state images (uniform minibatches with replacement).

    A host loop over one jitted step: the pretraining happens once, before RL, and a Python loop
    avoids the slow conv-inside-a-loop path of XLA:CPU. Returns the state and per-step metrics.
    `progress`: a bar of the steps (`run_log.bar`) with the mean loss of each LOSS_EVERY steps, read
    once per LOSS_EVERY steps so that the host waits for the device no more often.
    """
    update = make_update(networks, config)
    batch_size = min(config.vae.batch_size, images.shape[0])

    @jax.jit
    def step(state, images, key):
        key_batch, key_update = jax.random.split(key)
        index = jax.random.randint(key_batch, (batch_size,), 0, images.shape[0])
        return update(state, images[index], key_update)

    history = []
    with run_log.bar(num_steps, "VAE pretraining", "step", progress) as steps:
        for step_key in jax.random.split(key, num_steps):
            state, metrics = step(state, images, step_key)
            history.append(metrics)
            if len(history) % LOSS_EVERY == 0 and not steps.disable:
                losses = jax.device_get([m["vae/loss"] for m in history[-LOSS_EVERY:]])
                steps.set_postfix(loss=f"{np.mean(losses):.1f}", refresh=False)
            steps.update()
    return state, {k: np.asarray([m[k] for m in history]) for k in history[0]}


def held_out_r2(train_y: np.ndarray, test_y: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """R^2 = 1 - sum (y - y^)^2 / sum (y - mean_train(y))^2 per target, on the test set."""
    residual = np.asarray(test_y) - np.asarray(predicted)
    total = np.asarray(test_y) - np.asarray(train_y).mean(axis=0)
    return 1.0 - np.sum(residual**2, axis=0) / np.sum(total**2, axis=0)


def linear_probe_r2(
    train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray, test_y: np.ndarray, ridge: float = 1e-3
) -> np.ndarray:
    """Held-out R^2 per target of a ridge-regularised affine map from features to targets."""

    def with_bias(x):
        return np.concatenate([x, np.ones((x.shape[0], 1))], axis=1)

    design = with_bias(np.asarray(train_x, np.float64))
    gram = design.T @ design + ridge * len(design) * np.eye(design.shape[1])
    weights = np.linalg.solve(gram, design.T @ np.asarray(train_y, np.float64))
    return held_out_r2(train_y, test_y, with_bias(np.asarray(test_x, np.float64)) @ weights)


def nearest_neighbour_r2(
    train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray, test_y: np.ndarray, k: int = 10
) -> np.ndarray:
    """Held-out R^2 per target of the mean target of the k nearest training features (Euclidean):
    whether the features hold the targets at all, linearly or not."""
    train_x, train_targets = jnp.asarray(train_x, jnp.float32), jnp.asarray(train_y, jnp.float32)
    squared_norms = jnp.sum(train_x**2, axis=1)

    @jax.jit
    def predict(x):
        distances = squared_norms[None] - 2 * x @ train_x.T  # + |x|^2, the same for every neighbour
        _, index = jax.lax.top_k(-distances, k)
        return jnp.mean(train_targets[index], axis=1)

    test_x = np.asarray(test_x, np.float32)
    predicted = np.concatenate([np.asarray(predict(test_x[i : i + 1024])) for i in range(0, len(test_x), 1024)])
    return held_out_r2(train_y, test_y, predicted)
