"""Running scale estimates that normalise the VICE and RND rewards, as pure functions.

Algorithm 1 of the paper: "update running estimate of standard deviations of classifier and RND
reward"; the update coefficient is 0.99 (Appendix B). The scale starts at 1 and follows
s <- c s + (1 - c) max(std(x), floor) after each batch. No mean is subtracted, as in the
authors' code, unless asked (`center`, `Config.extrinsic_reward_centering`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class RunningScale:
    scale: jax.Array


@struct.dataclass
class RunningMean:
    mean: jax.Array


def init_running_mean() -> RunningMean:
    return RunningMean(jnp.zeros((), jnp.float32))


def center(stats: RunningMean, raw: jax.Array, coefficient: float) -> tuple[jax.Array, RunningMean]:
    """Return (raw - m, updated stats), m from before this batch; m <- c m + (1 - c) mean(raw)."""
    return raw - stats.mean, RunningMean(coefficient * stats.mean + (1.0 - coefficient) * jnp.mean(raw))


def init_running_scale() -> RunningScale:
    return RunningScale(jnp.ones((), jnp.float32))


def update_running_scale(stats: RunningScale, values: jax.Array, coefficient: float, floor: float) -> RunningScale:
    """s <- c s + (1 - c) max(std(values), floor)."""
    batch_std = jnp.maximum(jnp.std(values), floor)
    return RunningScale(coefficient * stats.scale + (1.0 - coefficient) * batch_std)


def normalize(
    stats: RunningScale,
    raw: jax.Array,
    *,
    coefficient: float,
    floor: float,
    of_normalized: bool = False,
    clip: tuple[float, float] | None = None,
) -> tuple[jax.Array, RunningScale]:
    """Return (raw / s, updated stats), dividing by the scale from before this batch.

    `of_normalized=False` (the paper) estimates the std of the raw values, so s tracks std(raw).
    `of_normalized=True` is the authors' code: the std is taken of raw / s, whose fixed point is
    s = sqrt(std(raw)). `clip` bounds the normalised values (the authors clip RND at [0, 1000]).
    """
    normalized = raw / stats.scale
    new_stats = update_running_scale(stats, normalized if of_normalized else raw, coefficient, floor)
    if clip is not None:
        normalized = jnp.clip(normalized, *clip)
    return normalized, new_stats
