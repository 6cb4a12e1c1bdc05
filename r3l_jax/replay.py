"""On-device replay buffer as a pytree: a ring of trajectory segments, each observation stored once.

R3L's policies take turns of H steps (Algorithm 1), and a turn's experience enters its policy's
buffer when the turn ends. So the buffer stores whole segments: H + 1 observations and H
transitions (action and whatever else the caller keeps) for each of E parallel environments. The
next observation of step t is observation t + 1 of the same segment, so no frame is stored twice
(storing `next_obs` would double the pixel memory); the one extra observation per segment is the
state the turn ended in. Sampling is uniform over all stored transitions.

Observations may be any dict of arrays (uint8 pixels, float vectors, or VAE latents instead of
pixels); dtypes are kept. `ReplayState` has no Python state, so `jax.vmap` over seeds works on
`add` and `sample` as on any pure function.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

logger = logging.getLogger("r3l_jax")


@struct.dataclass
class ReplayState:
    observations: dict  # leaves [segments, H + 1, E, ...]
    transitions: dict  # leaves [segments, H, E, ...]
    write_index: jax.Array  # next segment slot to overwrite
    num_segments: jax.Array  # filled slots, <= capacity


def _spec(example: Any) -> dict:
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(tuple(x.shape), x.dtype), example)


def available_memory_bytes(device: jax.Device | None = None) -> int:
    """Free memory of the device (GPU: allocator limit minus use), or physical RAM on CPU."""
    device = device or jax.devices()[0]
    stats = device.memory_stats() if device.platform != "cpu" else None
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"] - stats.get("bytes_in_use", 0))
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


@dataclasses.dataclass(frozen=True)
class Replay:
    """Static layout of a buffer and the pure functions over its `ReplayState`. Build with `make_replay`."""

    observation_spec: dict
    transition_spec: dict
    capacity_segments: int
    segment_length: int
    num_envs: int

    @property
    def capacity(self) -> int:
        """Transitions held when full."""
        return self.capacity_segments * self.segment_length * self.num_envs

    @property
    def nbytes(self) -> int:
        """Bytes of one buffer (one seed)."""
        per_obs = sum(np.prod(s.shape) * s.dtype.itemsize for s in jax.tree.leaves(self.observation_spec))
        per_transition = sum(np.prod(s.shape) * s.dtype.itemsize for s in jax.tree.leaves(self.transition_spec))
        slots = self.capacity_segments * self.num_envs
        return int(slots * ((self.segment_length + 1) * per_obs + self.segment_length * per_transition))

    def describe(self) -> str:
        return (
            f"replay: {self.capacity:,} transitions ({self.capacity_segments:,} segments of "
            f"{self.segment_length} steps x {self.num_envs} envs), {self.nbytes / 2**20:,.1f} MiB per seed"
        )

    def init(self, batch_shape: tuple[int, ...] = ()) -> ReplayState:
        """Zero-filled buffers; `batch_shape=(num_seeds,)` gives one buffer per seed."""
        lead = batch_shape + (self.capacity_segments,)

        def zeros(spec, steps):
            return jax.tree.map(lambda s: jnp.zeros(lead + (steps, self.num_envs) + s.shape, s.dtype), spec)

        return ReplayState(
            zeros(self.observation_spec, self.segment_length + 1),
            zeros(self.transition_spec, self.segment_length),
            jnp.zeros(batch_shape, jnp.int32),
            jnp.zeros(batch_shape, jnp.int32),
        )

    def _check(self, name: str, spec: dict, data: dict, steps: int) -> None:
        want = jax.tree.map(lambda s: ((steps, self.num_envs) + s.shape, s.dtype), spec)
        got = jax.tree.map(lambda x: (tuple(x.shape), x.dtype), data)
        if jax.tree.structure(spec) != jax.tree.structure(data) or jax.tree.leaves(want) != jax.tree.leaves(got):
            raise ValueError(f"replay {name}: expected {want}, got {got}")

    def add(self, state: ReplayState, observations: dict, transitions: dict) -> ReplayState:
        """Write one segment: observations [H + 1, E, ...], transitions [H, E, ...]; overwrites the oldest."""
        self._check("observations", self.observation_spec, observations, self.segment_length + 1)
        self._check("transitions", self.transition_spec, transitions, self.segment_length)
        i = state.write_index

        def write(buffer, item):
            return jax.tree.map(lambda b, x: b.at[i].set(x), buffer, item)

        return ReplayState(
            write(state.observations, observations),
            write(state.transitions, transitions),
            (i + 1) % self.capacity_segments,
            jnp.minimum(state.num_segments + 1, self.capacity_segments),
        )

    def size(self, state: ReplayState) -> jax.Array:
        """Transitions stored."""
        return state.num_segments * self.segment_length * self.num_envs

    def sample_indices(self, state: ReplayState, key: jax.Array, batch_size: int) -> tuple[jax.Array, ...]:
        """Uniform (segment, step, env) triples over the filled part (all zeros while empty)."""
        key_segment, key_step, key_env = jax.random.split(key, 3)
        segment = jax.random.randint(key_segment, (batch_size,), 0, jnp.maximum(state.num_segments, 1))
        step = jax.random.randint(key_step, (batch_size,), 0, self.segment_length)
        env = jax.random.randint(key_env, (batch_size,), 0, self.num_envs)
        return segment, step, env

    def sample(self, state: ReplayState, key: jax.Array, batch_size: int, n_step: int = 1) -> dict:
        """A batch {'obs', 'next_obs', **transitions}, leaves [batch_size, ...], uniform over transitions.

        With `n_step` > 1, 'next_obs' is the observation k = min(n_step, H - t) steps after step t
        (the end of the turn cuts the return, so it never spans another policy's steps or a reset),
        'steps' is k, and 'later' holds steps t + 1 .. t + n_step - 1: their 'obs' and transitions,
        leaves [n_step - 1, batch_size, ...], and 'valid' (i < k), past which they repeat the turn's
        last step.
        """
        segment, step, env = self.sample_indices(state, key, batch_size)
        last = self.segment_length - 1
        steps = jnp.minimum(n_step, self.segment_length - step)
        batch = {
            "obs": jax.tree.map(lambda x: x[segment, step, env], state.observations),
            "next_obs": jax.tree.map(lambda x: x[segment, step + steps, env], state.observations),
            **jax.tree.map(lambda x: x[segment, step, env], state.transitions),
        }
        if n_step > 1:
            ahead = jnp.arange(1, n_step)[:, None]
            later = jnp.minimum(step + ahead, last)
            batch["steps"] = steps
            batch["later"] = {
                "obs": jax.tree.map(lambda x: x[segment, later, env], state.observations),
                **jax.tree.map(lambda x: x[segment, later, env], state.transitions),
                "valid": ahead < steps,
            }
        # The batch is materialised once: left free, XLA:GPU fused the index draws and the gather
        # into the patch extraction of every conv that reads the images, recomputing them per
        # patch element (one such fusion took 95 % of R3L's 10-seed policy update on an H100).
        return jax.lax.optimization_barrier(batch)


def make_replay(
    example_observation: dict,
    example_transition: dict,
    *,
    capacity: int,
    segment_length: int,
    num_envs: int = 1,
    num_seeds: int = 1,
    memory_bytes: int | None = None,
) -> Replay:
    """Lay out a buffer of `capacity` transitions (rounded down to whole segments) and check it fits.

    `example_observation` / `example_transition` are one step of one env (arrays or
    ShapeDtypeStructs). The byte size is logged before anything is allocated; a capacity below one
    segment, or buffers for `num_seeds` seeds larger than `memory_bytes` (default: the device's
    free memory), raise ValueError.
    """
    per_segment = segment_length * num_envs
    if capacity < per_segment:
        raise ValueError(
            f"replay capacity {capacity} is below one segment "
            f"({segment_length} steps x {num_envs} envs = {per_segment} transitions)"
        )
    replay = Replay(
        _spec(example_observation),
        _spec(example_transition),
        capacity // per_segment,
        segment_length,
        num_envs,
    )
    logger.info("%s, %d seed(s)", replay.describe(), num_seeds)
    limit = available_memory_bytes() if memory_bytes is None else memory_bytes
    if replay.nbytes * num_seeds > limit:
        raise ValueError(
            f"{replay.describe()}: {num_seeds} seed(s) need {replay.nbytes * num_seeds / 2**30:.2f} GiB "
            f"but only {limit / 2**30:.2f} GiB are available; lower the capacity"
        )
    return replay
