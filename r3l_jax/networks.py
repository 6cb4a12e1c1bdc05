"""Flax modules shared by the learners: conv trunks, the observation encoder, MLPs, actor, critics.

All modules take batched inputs (leading axes first). Images are uint8 HxWx3 and are rescaled to
[-1, 1] inside the trunk; float images are taken as already rescaled (mixup feeds those).

Convs come in implementations of one function with one parameter layout (`Config.conv_impl`),
computed in float32 or with bfloat16 inputs (`Config.conv_dtype`):
'lax' is `nn.Conv` / `nn.ConvTranspose`; 'patches' and 'patches_conv' are `PatchConv`, a patch
extraction without parameters followed by one matmul with the kernel; 'mixed' and 'mixed_vjp' are
`PatchConv` too, with windows for the pixel layer and lax convs after it. Under `jax.vmap` over
parameters (one set per seed) the lax conv becomes a grouped convolution, which XLA:GPU runs slowly
(its backward pass worse); the matmul becomes a batched matmul.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from r3l_jax.config import ConvDtype, ConvImpl, ConvSpec, ObsSpec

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


Pads = tuple[tuple[int, int], tuple[int, int]]


def conv_same_padding(in_hw: Sequence[int], kernel_size: Sequence[int], strides: Sequence[int]) -> Pads:
    """(low, high) per spatial axis of `nn.Conv(padding='SAME')`: output side ceil(input side / stride)."""
    return tuple(lax.padtype_to_pads(tuple(in_hw), tuple(kernel_size), tuple(strides), "SAME"))


def transposed_same_low_padding(kernel_size: int, stride: int) -> int:
    """Zeros before the stride-dilated input in `nn.ConvTranspose(padding='SAME')`, one axis.

    The dilated side (n - 1) s + 1 needs k + s - 2 more to give n s outputs of a stride-1 VALID conv;
    lax puts the larger half first, but never more than k - 1.
    """
    return min(kernel_size - 1, math.ceil((kernel_size + stride - 2) / 2))


def patches_by_slicing(x: jax.Array, window: Sequence[int], strides: Sequence[int], padding: Pads) -> jax.Array:
    """[..., H, W, C] -> [..., OH, OW, wh*ww*C]: each output pixel's window of the zero-padded input,
    ordered (wh, ww, C) as an HWIO kernel's rows."""
    x = jnp.pad(x, [(0, 0)] * (x.ndim - 3) + list(padding) + [(0, 0)])
    out_h, out_w = ((n - w) // s + 1 for n, w, s in zip(x.shape[-3:-1], window, strides, strict=True))
    windows = []
    for i in range(window[0]):
        rows = lax.slice_in_dim(x, i, i + (out_h - 1) * strides[0] + 1, strides[0], axis=x.ndim - 3)
        for j in range(window[1]):
            windows.append(lax.slice_in_dim(rows, j, j + (out_w - 1) * strides[1] + 1, strides[1], axis=x.ndim - 2))
    return jnp.concatenate(windows, axis=-1)


def patches_by_conv(x: jax.Array, window: Sequence[int], strides: Sequence[int], padding: Pads) -> jax.Array:
    """As `patches_by_slicing`, through `lax.conv_general_dilated_patches`, whose windows are ordered
    (C, wh, ww) instead: see `kernel_rows`."""
    flat = x.reshape((-1,) + x.shape[-3:])
    patches = lax.conv_general_dilated_patches(
        flat, tuple(window), tuple(strides), padding, dimension_numbers=("NHWC", "HWIO", "NHWC")
    )
    return patches.reshape(x.shape[:-3] + patches.shape[1:])


PATCH_EXTRACTORS = {
    "patches": patches_by_slicing,
    "patches_conv": patches_by_conv,
    "mixed": patches_by_slicing,
    "mixed_vjp": patches_by_slicing,
}
# The 'mixed' impls take windows only of layers with at most this many input channels (the pixels'):
# on XLA:GPU a conv of 3 input channels runs in a slow generic cuDNN engine.
PATCH_MAX_CHANNELS = 3


def kernel_rows(kernel: jax.Array, impl: ConvImpl) -> jax.Array:
    """HWIO kernel -> [kh*kw*cin, cout], rows in the order of that impl's patch features."""
    if impl == "patches_conv":
        kernel = jnp.moveaxis(kernel, 2, 0)  # (cin, kh, kw, cout), as conv_general_dilated_patches
    return kernel.reshape(-1, kernel.shape[-1])


def patch_conv(
    x: jax.Array, kernel: jax.Array, strides: Sequence[int], padding: Pads, impl: ConvImpl, dtype: ConvDtype
) -> jax.Array:
    """A conv (HWIO kernel, no bias) as patch extraction and one matmul of `dtype` inputs, float32 out."""
    patches = PATCH_EXTRACTORS[impl](x.astype(dtype), kernel.shape[:2], strides, padding)
    rows = kernel_rows(kernel, impl).astype(dtype)
    return jnp.einsum("...k,ko->...o", patches, rows, preferred_element_type=jnp.float32)


def lax_conv(x: jax.Array, kernel: jax.Array, strides: Sequence[int], padding: Pads, dtype: ConvDtype) -> jax.Array:
    """`nn.Conv`'s function (HWIO kernel, no bias) on `dtype` inputs, float32 out; any leading axes."""
    flat = x.reshape((-1,) + x.shape[-3:]).astype(dtype)
    y = lax.conv_general_dilated(
        flat,
        kernel.astype(dtype),
        tuple(strides),
        padding,
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        preferred_element_type=jnp.float32,
    )
    return y.reshape(x.shape[:-3] + y.shape[1:])


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def lax_conv_patch_kernel_grad(x, kernel, strides, padding, dtype):
    """`lax_conv` whose kernel gradient is one matmul of the input's windows by the output's
    cotangent: under `jax.vmap` over kernels, lax's own kernel gradient is a batch-grouped conv."""
    return lax_conv(x, kernel, strides, padding, dtype)


def _lax_conv_forward(x, kernel, strides, padding, dtype):
    return lax_conv(x, kernel, strides, padding, dtype), (x, kernel)


def _lax_conv_backward(strides, padding, dtype, residuals, cotangent):
    x, kernel = residuals
    _, input_pullback = jax.vjp(lambda x: lax_conv(x, kernel, strides, padding, dtype), x)
    (input_grad,) = input_pullback(cotangent)
    patches = patches_by_slicing(x.astype(dtype), kernel.shape[:2], strides, padding)
    rows = jnp.einsum("...k,...o->ko", patches, cotangent.astype(dtype), preferred_element_type=jnp.float32)
    return input_grad, rows.reshape(kernel.shape).astype(kernel.dtype)


lax_conv_patch_kernel_grad.defvjp(_lax_conv_forward, _lax_conv_backward)
# What the 'mixed' impls run for layers of more than PATCH_MAX_CHANNELS input channels.
DEEP_LAX_CONVS = {"mixed": lax_conv, "mixed_vjp": lax_conv_patch_kernel_grad}


def depth_to_space(x: jax.Array, factor: int = 2) -> jax.Array:
    """[..., H, W, f*f*C] -> [..., f*H, f*W, C]: each channel block becomes one sub-pixel."""
    *lead, h, w, c = x.shape
    x = x.reshape(*lead, h, w, factor, factor, c // factor**2)
    x = jnp.moveaxis(x, -3, -4)  # [..., H, f, W, f, C]
    return x.reshape(*lead, h * factor, w * factor, c // factor**2)


def transposed_phase_taps(kernel_size: int, stride: int) -> tuple[np.ndarray, tuple[int, int]]:
    """One axis of a SAME transposed conv as `stride` output phases of a stride-1 conv of the input.

    The dilated, padded input holds x[a] at s a + low, so output s a + p sums k[i] x[a + d] over the
    taps with p + i - low = s d. Returns taps[p, d - d_min, i] (1 where tap i feeds phase p from
    offset d) and the input padding (-d_min, d_max) that starts output a's window at x[a + d_min].
    """
    low = transposed_same_low_padding(kernel_size, stride)
    feeds = [
        (p, (p + i - low) // stride, i)
        for p in range(stride)
        for i in range(kernel_size)
        if (p + i - low) % stride == 0
    ]
    d_min, d_max = min(d for _, d, _ in feeds), max(d for _, d, _ in feeds)
    taps = np.zeros((stride, d_max - d_min + 1, kernel_size), np.float32)
    for p, d, i in feeds:
        taps[p, d - d_min, i] = 1.0
    return taps, (-d_min, d_max)


def patch_conv_transpose(x: jax.Array, kernel: jax.Array, stride: int, impl: ConvImpl, dtype: ConvDtype) -> jax.Array:
    """`nn.ConvTranspose(padding='SAME')` (HWIO kernel, no bias, one stride for both axes) without the
    zeros of the dilated input: a stride-1 conv to stride^2 phases of each output channel, then
    depth-to-space. For 3x3, stride 2: a 2x2 window; 9 of its 16 (offset, phase) pairs carry a tap."""
    (taps_h, pad_h), (taps_w, pad_w) = (transposed_phase_taps(k, stride) for k in kernel.shape[:2])
    # HIGHEST: only picks kernel entries, which TF32 (GPU default precision) would round.
    phases = jnp.einsum("pai,qbj,ijco->abcpqo", taps_h, taps_w, kernel, precision=lax.Precision.HIGHEST)
    phases = phases.reshape(phases.shape[:3] + (-1,))  # HWIO, output channels ordered (p, q, cout)
    return depth_to_space(patch_conv(x, phases, (1, 1), (pad_h, pad_w), impl, dtype), stride)


class PatchConv(nn.Module):
    """`nn.Conv(padding='SAME')` (or, `transposed`, `nn.ConvTranspose(padding='SAME')`) as patch
    extraction and one matmul: the same function, parameter names, shapes and initialisers."""

    features: int
    kernel_size: tuple[int, int] = (3, 3)
    strides: tuple[int, int] = (1, 1)
    transposed: bool = False
    impl: ConvImpl = "patches"  # or 'patches_conv'
    dtype: ConvDtype = "float32"
    kernel_init: Callable = nn.linear.default_kernel_init
    bias_init: Callable = nn.initializers.zeros_init()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", self.kernel_init, (*self.kernel_size, x.shape[-1], self.features), jnp.float32)
        bias = self.param("bias", self.bias_init, (self.features,), jnp.float32)
        if self.transposed:
            if self.strides[0] != self.strides[1]:
                raise ValueError(f"PatchConv(transposed=True) takes one stride for both axes, got {self.strides}")
            return patch_conv_transpose(x, kernel, self.strides[0], self.impl, self.dtype) + bias
        padding = conv_same_padding(x.shape[-3:-1], self.kernel_size, self.strides)
        if self.impl in DEEP_LAX_CONVS and x.shape[-1] > PATCH_MAX_CHANNELS:
            return DEEP_LAX_CONVS[self.impl](x, kernel, self.strides, padding, self.dtype) + bias
        return patch_conv(x, kernel, self.strides, padding, self.impl, self.dtype) + bias


def conv3x3(
    features: int,
    strides: int,
    conv: ConvSpec,
    transposed: bool = False,
    name: str | None = None,
) -> nn.Module:
    """A 3x3 SAME conv (or transposed conv) layer computed as `conv` says (module docstring).

    Inside `nn.compact`, pass `name`: the default names of nn.Conv and PatchConv differ, and a
    checkpoint written with one impl must load into the other.
    """
    if conv.impl == "lax":
        # float32 accumulation and outputs, as PatchConv's, so both impls round the same things.
        args = dict(strides=(strides, strides), padding="SAME", dtype=conv.dtype, name=name)
        if transposed:
            return nn.ConvTranspose(features, (3, 3), preferred_element_type=jnp.float32, **args)
        accumulate_float32 = functools.partial(lax.conv_general_dilated, preferred_element_type=jnp.float32)
        return nn.Conv(features, (3, 3), conv_general_dilated=accumulate_float32, **args)
    return PatchConv(features, (3, 3), (strides, strides), transposed, conv.impl, conv.dtype, name=name)


class ConvTrunk(nn.Module):
    """3x3 stride-2 SAME convs with LeakyReLU, no pooling, flattened (the paper's conv encoders)."""

    filters: Sequence[int]
    conv: ConvSpec = ConvSpec()

    @nn.compact
    def __call__(self, pixels: jax.Array) -> jax.Array:
        x = pixels_to_signed_unit(pixels)
        for i, features in enumerate(self.filters):
            x = nn.leaky_relu(conv3x3(features, 2, self.conv, name=f"Conv_{i}")(x))
        return x.reshape(x.shape[:-3] + (-1,))


class MLP(nn.Module):
    """ReLU hidden layers (each after a LayerNorm with `layer_norm`), linear output."""

    hidden: Sequence[int]
    out_dim: int
    kernel_init: Callable = nn.linear.default_kernel_init
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.Dense(width, kernel_init=self.kernel_init)(x)
            x = nn.relu(nn.LayerNorm()(x) if self.layer_norm else x)
        return nn.Dense(self.out_dim, kernel_init=self.kernel_init)(x)


class ObservationEncoder(nn.Module):
    """Image through a conv trunk (if the spec has one), then the vectors concatenated after it."""

    spec: ObsSpec
    conv_filters: Sequence[int]
    conv: ConvSpec = ConvSpec()

    @nn.compact
    def __call__(self, obs: Observation) -> jax.Array:
        check_observation(self.spec, obs)
        parts = [obs[name].astype(jnp.float32) for name, _ in self.spec.vector_dims]
        if self.spec.image_key is not None:
            parts.insert(0, ConvTrunk(self.conv_filters, self.conv)(obs[self.spec.image_key]))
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
    layer_norm: bool = False

    @nn.compact
    def __call__(self, features: jax.Array, action: jax.Array) -> jax.Array:
        heads = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num_critics,
        )(self.hidden, 1, layer_norm=self.layer_norm)
        return heads(jnp.concatenate([features, action], axis=-1))[..., 0]


class Critic(nn.Module):
    """Encoder plus twin Q heads. The encoder belongs to the critic (see `r3l_jax.sac`)."""

    spec: ObsSpec
    conv_filters: Sequence[int]
    hidden: Sequence[int]
    num_critics: int
    conv: ConvSpec = ConvSpec()
    layer_norm: bool = False

    def setup(self):
        self.encoder = ObservationEncoder(self.spec, self.conv_filters, self.conv)
        self.heads = QEnsemble(self.hidden, self.num_critics, self.layer_norm)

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
