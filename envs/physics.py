"""Two physics engines behind one pure function: (qpos, qvel, ctrl) -> (qpos, qvel) for a control step.

* `mjx`: MuJoCo MJX, traced into the caller's XLA program; fast for large batches on a GPU.
* `c`: MuJoCo's C engine on host threads (`mujoco.rollout`), reached through `jax.pure_callback`,
  so it still runs under jit, vmap and scan, from CPU or GPU programs. Small batches are its
  regime: MJX pays a fixed latency per substep whatever the batch, and on a CPU it is far slower
  than the C engine at every batch size.

The physics state carried between control steps is (qpos, qvel) alone, in float32 for both
engines; each control step starts the solver cold, so the two engines see the same inputs.

A control step also comes in two halves, `Physics.launch` and `Physics.collect`: the C engine's
launch hands the batch to its host threads and returns at once, so a program may place device
work between the halves (the learner's updates: `r3l_jax.iteration`) and have it run while the
host steps the physics (`envs.Env.launch_step`, `envs.Env.finish_step`).
"""

from __future__ import annotations

import itertools
import math
import os
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx, rollout


class Physics(NamedTuple):
    """One control step, (qpos, qvel, ctrl) -> (qpos, qvel): `step` at once, or in two halves as
    `collect(launch(qpos, qvel, ctrl))`.

    `launch` returns a handle (a pytree of arrays) that only `collect` may read, exactly once.
    XLA orders work by data alone (it drops optimization barriers), so the halves take part in
    data dependencies: `launched(handle)` is a True scalar that exists only once the launch has
    run, for work to read that must start after it; `collect(handle, after)` takes arrays `after`
    that it ignores but that must exist before the collection runs.
    """

    step: Callable[[jax.Array, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]
    launch: Callable[[jax.Array, jax.Array, jax.Array], Any]
    collect: Callable[..., tuple[jax.Array, jax.Array]]
    launched: Callable[[Any], jax.Array]


ENGINES = ("mjx", "c", "auto")

# Smallest batch at which `auto` picks MJX over the C engine on all host threads. Up to 4096 envs,
# the largest batch `python -m benchmarks.env_throughput` measured on a GPU host, the C engine won
# on two of the three tasks (benchmarks/results/decisions_without_raw_output.md), so MJX is picked
# only beyond the measured range. On a CPU the C engine wins at every batch size
# (benchmarks/results/env_throughput_cpu_2core.json), so `auto` never picks MJX there.
MJX_CROSSOVER_BATCH = {"gpu": 8192}


def choose_engine(engine: str, num_envs: int, platform: str | None = None) -> str:
    if engine not in ENGINES:
        raise ValueError(f"unknown physics engine {engine!r}; choose one of {ENGINES}")
    if engine != "auto":
        return engine
    platform = platform or jax.default_backend()
    crossover = MJX_CROSSOVER_BATCH.get(platform, math.inf)
    return "mjx" if num_envs >= crossover else "c"


def make_mjx_physics(model: mujoco.MjModel, substeps: int) -> Physics:
    """MJX traced into the program: the launch is the whole step, the collection passes it on."""
    mjx_model = mjx.put_model(model)

    def step(qpos, qvel, ctrl):
        data = mjx.make_data(mjx_model).replace(qpos=qpos, qvel=qvel, ctrl=ctrl)
        data = jax.lax.fori_loop(0, substeps, lambda _, d: mjx.step(mjx_model, d), data)
        return data.qpos, data.qvel

    # Nothing runs on the host, so nothing needs ordering.
    return Physics(step, step, lambda stepped, after=(): stepped, lambda stepped: jnp.array(True))


class _HostStepper:
    """Steps a batch of states with `mujoco.rollout` on a persistent thread pool, one MjData per
    thread (the calling thread alone for a single state)."""

    def __init__(self, model: mujoco.MjModel, substeps: int, num_threads: int):
        full_physics = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
        if mujoco.mj_stateSize(model, full_physics) != 1 + model.nq + model.nv:
            raise ValueError("the C engine carries (time, qpos, qvel) only; this model has more state")
        self.model, self.substeps = model, substeps
        self.serial = rollout.Rollout(nthread=0)
        self.pool = rollout.Rollout(nthread=num_threads) if num_threads > 1 else self.serial
        self.datas = [mujoco.MjData(model) for _ in range(max(1, num_threads))]
        self.lock = threading.Lock()  # the MjData are shared by all calls

    def __call__(self, packed: np.ndarray) -> np.ndarray:
        """[..., nq + nv + nu] (qpos, qvel, ctrl) -> [..., nq + nv] float32 (qpos, qvel) one control
        step later."""
        m = self.model
        packed = np.asarray(packed, np.float64)
        batch_shape, width = packed.shape[:-1], m.nq + m.nv
        packed = packed.reshape(-1, packed.shape[-1])
        batch = packed.shape[0]
        state0 = np.zeros((batch, 1 + width))  # mjSTATE_FULLPHYSICS: time, qpos, qvel
        state0[:, 1:] = packed[:, :width]
        control = np.repeat(packed[:, None, width:], self.substeps, axis=1)
        trajectory = np.empty((batch, self.substeps, state0.shape[1]))
        sensordata = np.empty((batch, self.substeps, m.nsensordata))
        # The pool takes exactly one MjData per thread, whatever the batch.
        runner, datas = (self.pool, self.datas) if batch > 1 else (self.serial, self.datas[:1])
        with self.lock:
            runner.rollout(
                [m] * batch,
                datas,
                state0,
                control,
                skip_checks=True,
                nstep=self.substeps,
                state=trajectory,
                sensordata=sensordata,
                control_spec=mujoco.mjtState.mjSTATE_CTRL.value,
            )
        return trajectory[:, -1, 1:].reshape(*batch_shape, width).astype(np.float32)


class _Launches:
    """Control steps in flight on a background thread, each under a ticket that `collect` redeems."""

    def __init__(self, stepper: _HostStepper):
        self.stepper = stepper
        self.worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mujoco-c-engine")
        self.tickets = itertools.count(1)
        self.pending: dict[int, Future] = {}
        self.lock = threading.Lock()

    def launch(self, packed: np.ndarray) -> np.ndarray:
        packed = np.array(packed)  # copied now: the callback's operand buffer is freed on return
        with self.lock:
            ticket = next(self.tickets) % (2**31 - 1) + 1  # a positive int32 on the device
            self.pending[ticket] = self.worker.submit(self.stepper, packed)
        return np.full(packed.shape[:-1], ticket, np.int32)

    def collect(self, tickets: np.ndarray, *_after: np.ndarray) -> np.ndarray:
        ticket = int(np.asarray(tickets).flat[0])  # one launch covered the whole batch
        with self.lock:
            future = self.pending.pop(ticket)
        return future.result()


def make_c_physics(model: mujoco.MjModel, substeps: int, num_threads: int | None = None) -> Physics:
    """MuJoCo C on host threads, reached through `jax.pure_callback`: `step` is one callback that
    returns the stepped batch; `launch` starts the batch's step on a background thread and returns
    a ticket, and `collect` waits for that step's result."""
    stepper = _HostStepper(model, substeps, num_threads or os.cpu_count() or 1)
    launches = _Launches(stepper)
    width = model.nq + model.nv

    def pack(qpos, qvel, ctrl):
        # One array each way: every operand and result of a callback is one copy between the device
        # and the host.
        return jnp.concatenate([x.astype(jnp.float32) for x in (qpos, qvel, ctrl)], axis=-1)

    def unpack(new_state):
        return new_state[..., : model.nq], new_state[..., model.nq :]

    def result(batch_shape):
        return jax.ShapeDtypeStruct(batch_shape + (width,), jnp.float32)

    def step(qpos, qvel, ctrl):
        packed = pack(qpos, qvel, ctrl)
        return unpack(jax.pure_callback(stepper, result(packed.shape[:-1]), packed, vmap_method="broadcast_all"))

    def launch(qpos, qvel, ctrl):
        packed = pack(qpos, qvel, ctrl)
        ticket = jax.ShapeDtypeStruct(packed.shape[:-1], jnp.int32)
        return jax.pure_callback(launches.launch, ticket, packed, vmap_method="broadcast_all")

    def collect(ticket, after=()):
        operands = (ticket, *jax.tree.leaves(after))
        return unpack(jax.pure_callback(launches.collect, result(ticket.shape), *operands, vmap_method="broadcast_all"))

    def launched(ticket):
        return jnp.all(ticket > 0)  # tickets are positive

    return Physics(step, launch, collect, launched)


def make_physics(
    model: mujoco.MjModel, substeps: int, engine: str, num_envs: int, num_threads: int | None = None
) -> tuple[str, Physics]:
    """The engine `engine` resolves to (see `choose_engine`) and its control step."""
    chosen = choose_engine(engine, num_envs)
    if chosen == "mjx":
        return chosen, make_mjx_physics(model, substeps)
    return chosen, make_c_physics(model, substeps, num_threads)
