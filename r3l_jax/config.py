"""Static hyper-parameters of the learners: one frozen dataclass, outside the train-state pytree.

Defaults are the bold values of the paper's hyper-parameter table (Appendix B). Where the authors'
code used another value, the field's comment says so; the code's behaviour is kept as an option only
where it changes results.
"""

from __future__ import annotations

import dataclasses
from typing import Literal, get_args

# How every 3x3 conv and transposed conv is computed (r3l_jax.networks): 'lax' is nn.Conv and
# nn.ConvTranspose; 'patches' and 'patches_conv' take each output pixel's window (by strided slices,
# or by lax.conv_general_dilated_patches) and multiply the windows by the kernel in one matmul. Same
# function, same parameters: a checkpoint of one loads into another. Under jax.vmap over seeds the
# lax conv becomes a grouped convolution, slow on XLA:GPU; the matmul becomes a batched matmul.
# 'mixed' takes windows for the pixel layer only (3 input channels, where cuDNN falls back to a slow
# generic engine) and runs every deeper conv as a lax conv: under vmap a grouped conv, which cuDNN
# runs as an implicit GEMM, with no window array written and read back; 'mixed_vjp' is the same
# forward with the kernel gradient taken as one matmul of windows (lax's own is a batch-grouped
# conv, the slow part of 'lax' learners under vmap). `python -m benchmarks.update_throughput
# --conv-impls patches mixed mixed_vjp` measures them against 'patches': on a 2-core CPU they lose
# once seeds are vmapped (benchmarks/results/update_throughput_mixed_cpu_2core.json); on a GPU,
# where an H100 profile of the lax VICE reward spends most of its time on the pixel layer in the
# generic engine (benchmarks/results/update_throughput_vice_reward_lax_h100.txt), they are not
# measured yet.
ConvImpl = Literal["lax", "patches", "patches_conv", "mixed", "mixed_vjp"]
# 'patches' is the default: with seeds vmapped, and inside a rolled lax.scan, it beat 'lax' and
# 'patches_conv' on a 2-core CPU (whose grouped convs are slow: 'patches_conv' takes its windows
# with a depthwise identity conv, a grouped conv itself), and a conv summed over its nine kernel
# taps lost to it there and on one H100, where 'lax' does not pay for the forward-only VICE reward
# either (benchmarks/results/decisions_without_raw_output.md). There the largest kernel of
# 'patches' builds the classifier's second-layer windows, [256, 8, 8, 576] per seed.
DEFAULT_CONV_IMPL: ConvImpl = "patches"
# What the convs multiply: 'float32', or 'bfloat16' windows and kernels with float32 accumulation
# (parameters, biases, everything after the conv trunks and all optimizer state stay float32).
# float32 is the default: bfloat16 gained too little speed on one H100 to trade precision for, and
# none on a 2-core CPU (benchmarks/results/decisions_without_raw_output.md).
ConvDtype = Literal["float32", "bfloat16"]
CONV_DTYPES: tuple[ConvDtype, ...] = get_args(ConvDtype)
CONV_IMPLS: tuple[ConvImpl, ...] = get_args(ConvImpl)
VAEEncoderHead = Literal["flatten", "keypoints"]
VAE_ENCODER_HEADS: tuple[VAEEncoderHead, ...] = get_args(VAEEncoderHead)

_RULES = {
    "> 0": lambda v: v > 0,
    ">= 0": lambda v: v >= 0,
    "in (0, 1]": lambda v: 0 < v <= 1,
    "in [0, 1]": lambda v: 0 <= v <= 1,
    "in [0, 1)": lambda v: 0 <= v < 1,
}


def _check(config, rule: str, *names: str) -> None:
    """ValueError naming the first of the fields `names` (a tuple field: any of its items) that
    breaks `rule`, a key of `_RULES`: a setting no learner can run with stops before anything runs."""
    for name in names:
        value = getattr(config, name)
        items = value if isinstance(value, tuple) else (value,)
        if not all(_RULES[rule](v) for v in items):
            each = " (each)" if isinstance(value, tuple) else ""
            raise ValueError(f"{type(config).__name__}.{name} must be {rule}{each}, got {value}")


@dataclasses.dataclass(frozen=True)
class ConvSpec:
    """How every 3x3 conv and transposed conv of a network is computed (`ConvImpl`, `ConvDtype`)."""

    impl: ConvImpl = DEFAULT_CONV_IMPL
    dtype: ConvDtype = "float32"


@dataclasses.dataclass(frozen=True)
class ObsSpec:
    """What the learner's observation dict holds (trailing shapes; batch axes come first).

    `image_key` names a uint8 HxWx3 image that goes through a conv encoder; `None` means no image
    (the state-observation ablation, or latents of the frozen VAE). `vector_dims` lists the float
    vectors concatenated after the encoder, in order.
    """

    image_key: str | None = "pixels"
    image_shape: tuple[int, int, int] = (32, 32, 3)
    vector_dims: tuple[tuple[str, int], ...] = (("claw_qpos", 9), ("last_action", 9))

    @property
    def keys(self) -> tuple[str, ...]:
        image = () if self.image_key is None else (self.image_key,)
        return image + tuple(name for name, _ in self.vector_dims)


PROPRIOCEPTION = (("claw_qpos", 9), ("last_action", 9))


def pixel_obs_spec(image_size: int = 32) -> ObsSpec:
    """Pixels plus proprioception: what every pixel method of the paper observes."""
    return ObsSpec("pixels", (image_size, image_size, 3), PROPRIOCEPTION)


def latent_obs_spec(latent_dim: int) -> ObsSpec:
    """The frozen VAE's latent mean in place of pixels, plus proprioception."""
    return ObsSpec(None, (0, 0, 0), (("latent", latent_dim),) + PROPRIOCEPTION)


def state_obs_spec(state_dim: int) -> ObsSpec:
    """One flat 'state' vector (the state-observation ablation and toy tasks)."""
    return ObsSpec(None, (0, 0, 0), (("state", state_dim),))


@dataclasses.dataclass(frozen=True)
class SACConfig:
    # What actor and critic observe; None: `Config.obs`. `latent_obs_spec` for the frozen VAE.
    obs: ObsSpec | None = None
    conv_filters: tuple[int, ...] = (64, 64, 64)
    hidden: tuple[int, ...] = (512, 512)
    num_critics: int = 2
    learning_rate: float = 3e-4
    discount: float = 0.99
    tau: float = 0.005
    batch_size: int = 256
    initial_alpha: float = 1.0
    # None: the automatic target -|A| (Haarnoja et al. 2018b, Sec. 5).
    target_entropy: float | None = None
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    # LayerNorm after every hidden layer of the Q heads (RLPD, Ball et al. 2023; DroQ, Hiraoka et
    # al. 2022): beyond the paper, off by default.
    critic_layer_norm: bool = False
    # n-step returns (DrQ-v2, Yarats et al. 2021): the critic's target sums the rewards of n steps
    # of the turn and bootstraps gamma^n later; beyond the paper, 1 (one-step SAC) by default.
    n_step: int = 1

    def __post_init__(self):
        positive = ("conv_filters", "hidden", "num_critics", "learning_rate", "batch_size", "initial_alpha", "n_step")
        _check(self, "> 0", *positive)
        _check(self, "in [0, 1]", "discount")
        _check(self, "in (0, 1]", "tau")
        if self.log_std_min >= self.log_std_max:
            raise ValueError(
                f"SACConfig.log_std_min must be < log_std_max, got {self.log_std_min} >= {self.log_std_max}"
            )


@dataclasses.dataclass(frozen=True)
class VICEConfig:
    # What the classifier observes; None: `Config.obs` (the authors': its image alone).
    obs: ObsSpec | None = None
    conv_filters: tuple[int, ...] = (64, 64, 64)
    hidden: tuple[int, ...] = (512, 512)
    learning_rate: float = 1e-4
    # Per class: each VICE step sees `batch_size` goal examples and `batch_size` replay images, as
    # in the authors' code (128 + 128).
    batch_size: int = 128
    # 'images_and_labels' is mixup as published (Zhang et al. 2018) and as the paper says; the
    # authors' code assigned the mixed images to a misspelled variable, so only the labels were
    # mixed: 'labels_only' reproduces that. 'none' turns mixup off.
    mixup: Literal["images_and_labels", "labels_only", "none"] = "images_and_labels"

    def __post_init__(self):
        _check(self, "> 0", "conv_filters", "hidden", "learning_rate", "batch_size")


@dataclasses.dataclass(frozen=True)
class RNDConfig:
    # What target and predictor observe; None: `Config.obs` (the authors': the policy's keys).
    obs: ObsSpec | None = None
    conv_filters: tuple[int, ...] = (16, 32, 64)
    # The paper's bold value; the authors' code used (256, 256).
    hidden: tuple[int, ...] = (512, 512)
    embedding_dim: int = 512
    # The paper's bold value; the authors' code used 1e-4.
    learning_rate: float = 3e-4
    # No batch size: the predictor trains on each SAC batch of its policy, as in the authors' code.
    # Every weight and bias of the frozen target is redrawn from N(0, target_init_std**2), as in
    # the authors' code; the predictor keeps Flax's default initialisation.
    target_init_std: float = 0.1
    # 'paper': error / running std of the raw error (Algorithm 1). 'authors': the running std is
    # estimated from already-normalised errors (its fixed point is sqrt of the raw std) and the
    # reward is clipped to [0, reward_clip].
    normalization: Literal["paper", "authors"] = "paper"
    reward_clip: float = 1000.0

    def __post_init__(self):
        positive = ("conv_filters", "hidden", "embedding_dim", "learning_rate", "target_init_std")
        _check(self, "> 0", *positive, "reward_clip")


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    conv_filters: tuple[int, ...] = (64, 64, 32)
    # Upsampling layers of the decoder (each x2), then one 3-channel stride-1 conv to logits.
    deconv_filters: tuple[int, ...] = (64, 64, 32)
    # 'transpose': 3x3 stride-2 transposed convs, as the authors'. 'subpixel': a 3x3 conv to 4x the
    # channels, then depth-to-space (Shi et al. 2016); it can represent every 3x3 stride-2
    # transposed conv, and its gradient is much faster on XLA:CPU
    # (benchmarks/results/decisions_without_raw_output.md).
    upsampling: Literal["transpose", "subpixel"] = "transpose"
    # 'flatten': the conv map flattened into the dense layer to (mean, log-variance), as the authors'.
    # 'keypoints': convs after the first at stride 1, then each channel's soft-argmax position
    # (vae.KeypointTrunk); only it gives the free object's yaw a linear code
    # (experiments/results/vae_probe_free_object.md).
    encoder_head: VAEEncoderHead = "flatten"
    latent_dim: int = 16
    beta: float = 0.5
    learning_rate: float = 1e-4
    batch_size: int = 256
    # 'bernoulli' (the authors' choice, default): sigmoid cross-entropy against pixels in [0, 1].
    # 'gaussian': squared error with fixed std `gaussian_std` on the sigmoid mean.
    likelihood: Literal["bernoulli", "gaussian"] = "bernoulli"
    gaussian_std: float = 0.1

    def __post_init__(self):
        positive = ("conv_filters", "deconv_filters", "latent_dim", "learning_rate", "batch_size", "gaussian_std")
        _check(self, "> 0", *positive)
        _check(self, ">= 0", "beta")


@dataclasses.dataclass(frozen=True)
class Config:
    """Everything static the learners need; override with `dataclasses.replace`.

    `obs` is the environment's observation; VICE and the VAE read its image, SAC and RND read it
    unless their own `obs` overrides it.
    """

    obs: ObsSpec = ObsSpec()
    action_dim: int = 9
    sac: SACConfig = SACConfig()
    vice: VICEConfig = VICEConfig()
    rnd: RNDConfig = RNDConfig()
    vae: VAEConfig = VAEConfig()
    # Update coefficient of the running std estimates that normalise the VICE and RND rewards.
    reward_scale_coefficient: float = 0.99
    reward_scale_floor: float = 1e-3
    # Subtract a running mean (the same coefficient) from the extrinsic reward before dividing it by
    # its std: beyond the paper, off by default. Un-centred classifier logits over a small std can
    # make every step's reward near -100; in a task that never ends, a constant shift of the reward
    # leaves the order of policies as it is and only moves Q.
    extrinsic_reward_centering: bool = False
    # Of SAC's encoder, the VICE classifier, RND's networks and the VAE (see `ConvImpl`).
    conv_impl: ConvImpl = DEFAULT_CONV_IMPL
    conv_dtype: ConvDtype = "float32"

    def __post_init__(self):
        _check(self, "> 0", "action_dim", "reward_scale_floor")
        _check(self, "in [0, 1)", "reward_scale_coefficient")

    @property
    def conv(self) -> ConvSpec:
        return ConvSpec(self.conv_impl, self.conv_dtype)

    @property
    def sac_obs(self) -> ObsSpec:
        return self.obs if self.sac.obs is None else self.sac.obs

    @property
    def rnd_obs(self) -> ObsSpec:
        return self.obs if self.rnd.obs is None else self.rnd.obs

    @property
    def vice_obs(self) -> ObsSpec:
        return self.obs if self.vice.obs is None else self.vice.obs


def tiny(config: Config = Config()) -> Config:
    """The same learners at toy sizes: for tests and CPU smoke runs, never for results."""
    return dataclasses.replace(
        config,
        sac=dataclasses.replace(config.sac, conv_filters=(4, 4), hidden=(16, 16), batch_size=8),
        vice=dataclasses.replace(config.vice, conv_filters=(4, 4), hidden=(16,), batch_size=8),
        rnd=dataclasses.replace(config.rnd, conv_filters=(4, 4), hidden=(16,), embedding_dim=8),
        vae=dataclasses.replace(
            config.vae, conv_filters=(4, 4, 4), deconv_filters=(4, 4, 4), latent_dim=4, batch_size=8
        ),
    )
