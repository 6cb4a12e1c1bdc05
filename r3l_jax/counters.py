"""A step counter that cannot overflow with jax_enable_x64 off: two uint32 words, low and high."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class UInt64:
    hi: jax.Array
    lo: jax.Array


def zero() -> UInt64:
    return UInt64(jnp.zeros((), jnp.uint32), jnp.zeros((), jnp.uint32))


def add(counter: UInt64, n: int | jax.Array) -> UInt64:
    """counter + n for 0 <= n < 2**32, carrying into the high word on wrap-around."""
    lo = counter.lo + jnp.asarray(n, jnp.uint32)
    return UInt64(counter.hi + (lo < counter.lo).astype(jnp.uint32), lo)


def to_int(counter: UInt64) -> int:
    """The host-side Python int (outside jit)."""
    return (int(counter.hi) << 32) | int(counter.lo)
