"""The seeds axis of a run spread over the visible devices, and over hosts, with JAX's own sharding.

Seeds never exchange data, so every seed-batched state lives on a 1-D mesh named ("seeds",) with
`NamedSharding(mesh, P("seeds"))`, and each device runs the vmapped program on its own block of
seeds (`map_seeds`: `jax.shard_map` of the `jax.vmap`); nothing moves between devices while a run
trains. shard_map rather than jit's automatic partitioning because the C physics engine is a
`jax.pure_callback`: automatic partitioning runs a callback once, on device 0, so every env step
gathered all seeds' physics state there and reduced the result back (an all-gather and an
all-reduce per step in the compiled program, XLA:CPU with 4 host devices); inside shard_map each
device calls it with its own seeds.

How many devices N seeds use: the most that divide N evenly (the largest d <= D with N % d == 0),
with a warning when that is not all of them; e.g. 10 seeds on 8 devices use 5. Padding with dummy
seeds would keep every device busy but costs their compute and special cases in metrics,
checkpoints and the summary. With several processes, every process holds N / processes seeds (N must divide
evenly) on its first d local devices, so each host owns one contiguous slice of the seeds and seed
0 is on process 0.

What the scripts place and gather, they ask of the run's `Placement` (`Iteration.placement`), in
their own words: the seeds' keys, a copy for every seed, what all seeds share, a checkpoint's restore
target, results to the host, seed 0's view. The functions here that take a mesh are its mechanics,
and what `r3l_jax.iteration` builds the programs with.

Several hosts: `initialize_distributed` joins the processes of one run; process 0 alone writes the
run directory (`is_writer`), `Placement.to_host` gathers seed-sharded results to every process,
`from_process_0` hands every process process 0's value, and `barrier` orders process 0's writes
before the others read them. These are module functions, not the Placement's: they are about the
processes, hold no array on the mesh, and are called where no run is built yet (a sweep between
runs, a checkpoint's commit, the VAE before its copies are placed).
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

SEEDS = "seeds"

logger = logging.getLogger("r3l_jax")


def _env_int(name: str) -> int | None:
    value = os.environ.get(name)
    return None if value is None else int(value)


def initialize_distributed() -> bool:
    """Join a multi-process run when `JAX_COORDINATOR_ADDRESS` is set; call before any other JAX call.

    JAX itself reads JAX_COORDINATOR_ADDRESS (and JAX_LOCAL_DEVICE_IDS) but not the process count and
    index, so these come from JAX_NUM_PROCESSES and JAX_PROCESS_ID; where they are unset, JAX detects
    them from the cluster (Slurm, Open MPI, Kubernetes, Cloud TPU). Returns whether this is a
    distributed run.
    """
    if jax.distributed.is_initialized():
        return True
    if "JAX_COORDINATOR_ADDRESS" not in os.environ:
        return False
    jax.distributed.initialize(num_processes=_env_int("JAX_NUM_PROCESSES"), process_id=_env_int("JAX_PROCESS_ID"))
    return True


def devices_per_process(num_seeds: int, local_devices: int, processes: int = 1) -> int:
    """How many of its devices each process gives a run of `num_seeds`: the most that split its seeds evenly."""
    if num_seeds < 1:
        raise ValueError(f"num_seeds must be >= 1, got {num_seeds}")
    if num_seeds % processes:
        raise ValueError(f"{num_seeds} seeds cannot be split evenly over {processes} processes")
    local_seeds = num_seeds // processes
    return max(d for d in range(1, local_devices + 1) if local_seeds % d == 0)


def seed_devices(num_seeds: int, devices: Sequence[jax.Device] | None = None) -> list[jax.Device]:
    """The devices of `devices` (default: every visible device) that a run of `num_seeds` spreads its
    seeds over: the first `devices_per_process` of every process's own."""
    devices = list(jax.devices() if devices is None else devices)
    processes = sorted({d.process_index for d in devices})
    by_process = [[d for d in devices if d.process_index == p] for p in processes]
    count = devices_per_process(num_seeds, min(len(ds) for ds in by_process), len(processes))
    return [d for ds in by_process for d in ds[:count]]


def seed_mesh(num_seeds: int, devices: Sequence[jax.Device] | None = None) -> Mesh:
    """The ("seeds",) mesh of a run of `num_seeds` over `devices` (default: every visible device)."""
    devices = list(jax.devices() if devices is None else devices)
    chosen = seed_devices(num_seeds, devices)
    if len(chosen) < len(devices):
        logger.warning(
            "%d seeds on %d of the %d devices (the most that hold an equal number of seeds each), leaving %d idle",
            num_seeds,
            len(chosen),
            len(devices),
            len(devices) - len(chosen),
        )
    return Mesh(np.array(chosen), (SEEDS,))


def seeds_per_device(num_seeds: int, mesh: Mesh) -> int:
    if num_seeds % mesh.size:
        raise ValueError(f"{num_seeds} seeds cannot be split evenly over the {mesh.size} devices of the mesh")
    return num_seeds // mesh.size


def seed_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P(SEEDS))


def shard_seeds(tree: Any, mesh: Mesh) -> Any:
    """Every leaf (leading axis: seeds) placed on the devices owning its seeds."""
    return jax.device_put(tree, seed_sharding(mesh))


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Every leaf copied to every device of the mesh (what all seeds share, e.g. goal examples)."""
    return jax.device_put(tree, NamedSharding(mesh, P()))


def seed_sharded_shapes(tree: Any, mesh: Mesh) -> Any:
    """`jax.ShapeDtypeStruct`s of `tree`'s leaves with the seeds sharding: a restore target."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=seed_sharding(mesh)), tree)


def map_seeds(fn: Callable, mesh: Mesh, in_axes: int | tuple[int | None, ...] = 0) -> Callable:
    """`jax.vmap(fn, in_axes)` with each device of `mesh` mapping its own seeds; arguments mapped with
    axis None are replicated, and every output has the seeds axis first."""
    in_specs = P(SEEDS) if in_axes == 0 else tuple(P() if axis is None else P(SEEDS) for axis in in_axes)
    # No collective runs inside, so the varying-axis check has nothing to guard; it would only refuse
    # scans whose carry starts from replicated values (an evaluation rollout from the fixed starts).
    return jax.shard_map(
        jax.vmap(fn, in_axes=in_axes), mesh=mesh, in_specs=in_specs, out_specs=P(SEEDS), check_vma=False
    )


def first_local_seed(tree: Any) -> Any:
    """The lowest seed this process holds, taken from its own shard (no cross-device program): seed 0
    on process 0."""

    def first(x: jax.Array) -> jax.Array:
        shard = min(x.addressable_shards, key=lambda s: s.index[0].start or 0)
        return shard.data[0]

    return jax.tree.map(first, tree)


@dataclasses.dataclass(frozen=True)
class Placement:
    """Where the seed-batched arrays of a run of `num_seeds` seeds live (`mesh`), and how they come
    back: every placing and gathering a script does goes through here."""

    mesh: Mesh
    num_seeds: int

    def seed_keys(self, seed: int) -> jax.Array:
        """The seeds' initial keys, split from the run's `seed`, each on the device of its seed."""
        return shard_seeds(jax.random.split(jax.random.key(seed), self.num_seeds), self.mesh)

    def per_seed(self, tree: Any) -> Any:
        """A copy of `tree` for every seed (a leading seeds axis), each on the device of its seed: one
        state that all seeds start from, e.g. the frozen VAE. None stays None."""
        return shard_seeds(jax.tree.map(lambda x: jnp.stack([x] * self.num_seeds), tree), self.mesh)

    def everywhere(self, tree: Any) -> Any:
        """`tree` on every device, whole: what all seeds read, e.g. the goal examples."""
        return replicate(tree, self.mesh)

    def restore_target(self, like: Any) -> Any:
        """The abstract arrays, placed as the seeds are, that a checkpoint of states shaped `like`
        restores into."""
        return seed_sharded_shapes(like, self.mesh)

    def to_host(self, tree: Any) -> Any:
        """Seed-batched results (metrics, measures) as whole numpy arrays on every process."""
        if jax.process_count() == 1:
            return jax.device_get(tree)  # one batched transfer, where the gather copies leaf by leaf
        return multihost_utils.process_allgather(tree, tiled=True)

    def first_seed(self, tree: Any) -> Any:
        """One seed's view of seed-batched `tree`, read from this process's own shard: seed 0 on
        process 0, the one writing."""
        return first_local_seed(tree)


def is_writer() -> bool:
    """Whether this process writes the run's files (process 0 of a multi-process run)."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Wait until every process gets here (nothing to wait for in a single-process run)."""
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)


def from_process_0(tree: Any) -> Any:
    """Process 0's value of `tree` on every process, for what each computes itself but all seeds must
    share exactly (the pretrained VAE); unchanged in a single-process run."""
    if jax.process_count() == 1:
        return tree
    return jax.tree.map(jax.numpy.asarray, multihost_utils.broadcast_one_to_all(tree))
