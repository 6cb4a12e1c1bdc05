"""Control steps per second of the D'Claw tasks, per physics engine and batch size, in one run.

    python -m benchmarks.env_throughput [--tasks valve beads free_object] [--batch-sizes 1 10 100 1000 4096]
                                        [--contacts claw object] [--min-time 1.0] [--mjx-max-batch N]
                                        [--out env_throughput.json]

Columns, each at the environments' physics resolution (`envs.scene.FAST`) and for each contact set
of `--contacts` (`envs.scene.CONTACT_SETS`: "claw", the fingers colliding with each other and the
arena too, or "object", the fingers touching only the object), side by side:
  mjx          env.step on the MJX engine, jit(vmap) inside a lax.scan of control steps
  c            env.step on the C engine (mujoco.rollout through jax.pure_callback), same program
  python_loop  the baseline a user would write: MuJoCo C, a Python loop over envs, mj_step per env
  rollout      mujoco.rollout on all host threads with open-loop controls: the C engine's ceiling
A control step is 0.1 s of simulated time (10 Hz), physics only (no pixels: see render_throughput).
Compilation is excluded and reported apart.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import mujoco
import numpy as np
from mujoco import rollout

import envs
from envs import dclaw
from envs.env import EnvConfig
from envs.scene import CONTACT_SETS

ENGINES = ("mjx", "c")
BASELINES = ("python_loop", "rollout")


def _repeat_until(run, min_time: float) -> tuple[float, int]:
    """Seconds per call of `run`, calling it until `min_time` has passed (at least twice)."""
    run()
    calls, start = 0, time.perf_counter()
    while calls < 2 or time.perf_counter() - start < min_time:
        run()
        calls += 1
    return (time.perf_counter() - start) / calls, calls


def time_env(task: str, contacts: str, engine: str, batch: int, steps_per_call: int, min_time: float) -> dict:
    env = envs.load(task, physics=engine, num_envs=batch, image_size=None, contacts=contacts)
    keys = jax.random.split(jax.random.key(0), batch)
    states = jax.vmap(env.reset)(keys)
    actions = jax.random.uniform(jax.random.key(1), (steps_per_call, batch, env.action_size), minval=-1, maxval=1)

    def rollout_steps(states, actions):
        return jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a), None), states, actions)[0]

    program = jax.jit(rollout_steps)
    start = time.perf_counter()
    compiled = program.lower(states, actions).compile()
    compile_s = time.perf_counter() - start
    seconds, _ = _repeat_until(lambda: jax.block_until_ready(compiled(states, actions)), min_time)
    return {"compile_s": compile_s, "seconds_per_control_step": seconds / steps_per_call}


def time_python_loop(task: str, contacts: str, batch: int, steps_per_call: int, min_time: float) -> dict:
    env = envs.load(task, physics="c", image_size=None, contacts=contacts)
    model, substeps = env.mj_model, env.config.options.substeps
    datas = [mujoco.MjData(model) for _ in range(batch)]
    start_qpos = np.asarray(env.reset(jax.random.key(0)).physics.qpos)
    for d in datas:
        d.qpos[:] = start_qpos
    rng = np.random.default_rng(0)

    def run():
        for _ in range(steps_per_call):
            qpos = np.stack([d.qpos[: dclaw.NUM_JOINTS] for d in datas]).astype(np.float32)
            ctrl = np.asarray(dclaw.action_to_ctrl(rng.uniform(-1, 1, (batch, 9)).astype(np.float32), qpos)[0])
            for d, c in zip(datas, ctrl):
                d.ctrl[:] = c
                mujoco.mj_step(model, d, nstep=substeps)

    seconds, _ = _repeat_until(run, min_time)
    return {"seconds_per_control_step": seconds / steps_per_call}


def time_rollout(task: str, contacts: str, batch: int, steps_per_call: int, min_time: float) -> dict:
    env = envs.load(task, physics="c", image_size=None, contacts=contacts)
    model, substeps = env.mj_model, env.config.options.substeps
    threads = os.cpu_count() or 1
    datas = [mujoco.MjData(model) for _ in range(threads)]
    qpos = np.asarray(env.reset(jax.random.key(0)).physics.qpos, np.float64)
    state0 = np.tile(np.concatenate([[0.0], qpos, np.zeros(model.nv)]), (batch, 1))
    rng = np.random.default_rng(0)
    ctrl = np.repeat(rng.uniform(-0.4, 0.4, (batch, steps_per_call, 1, model.nu)), substeps, axis=2)
    ctrl = ctrl.reshape(batch, steps_per_call * substeps, model.nu)
    with rollout.Rollout(nthread=threads if threads > 1 else 0) as runner:
        seconds, _ = _repeat_until(
            lambda: runner.rollout(model, datas, state0, ctrl, nstep=steps_per_call * substeps), min_time
        )
    return {"seconds_per_control_step": seconds / steps_per_call}


def measure(task: str, contacts: str, column: str, batch: int, min_time: float) -> dict:
    # Enough control steps per call that dispatch overhead is amortised, few enough for big batches.
    steps = max(1, min(50, 2000 // batch))
    if column in ENGINES:
        result = time_env(task, contacts, column, batch, steps, min_time)
    elif column == "python_loop":
        result = time_python_loop(task, contacts, batch, steps, min_time)
    else:
        result = time_rollout(task, contacts, batch, steps, min_time)
    seconds = result["seconds_per_control_step"]
    return {
        "task": task,
        "contacts": contacts,
        "column": column,
        "batch": batch,
        **result,
        "control_steps_per_s": batch / seconds,
        "latency_ms": 1e3 * seconds,
    }


def contact_costs(results: list[dict], contacts: list[str]) -> list[str]:
    """Per cell timed under every contact set, each set's latency over the first set's."""
    by_cell: dict[tuple, dict[str, float]] = {}
    for r in results:
        by_cell.setdefault((r["task"], r["column"], r["batch"]), {})[r["contacts"]] = r["latency_ms"]
    return [
        f"{task:<12} {column:<12} {batch:>6} "
        + " ".join(f"{name} {latency[name] / latency[contacts[0]]:.2f}x" for name in contacts[1:])
        for (task, column, batch), latency in by_cell.items()
        if set(contacts) <= set(latency)
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="+", default=list(envs.TASKS), choices=list(envs.TASKS))
    parser.add_argument("--batch-sizes", nargs="+", type=int, default=[1, 10, 100, 1000, 4096])
    parser.add_argument("--columns", nargs="+", default=[*ENGINES, *BASELINES], choices=[*ENGINES, *BASELINES])
    parser.add_argument(
        "--contacts", nargs="+", default=[EnvConfig.contacts], choices=CONTACT_SETS, help="model versions to time"
    )
    parser.add_argument("--min-time", type=float, default=1.0, help="seconds of timed calls per cell")
    parser.add_argument("--mjx-max-batch", type=int, help="skip MJX above this batch (on a CPU, B=1000 takes minutes)")
    parser.add_argument("--out", help="write the results as JSON here")
    args = parser.parse_args()
    if min(args.batch_sizes) < 1:
        parser.error("batch sizes must be >= 1")

    machine = {
        "platform": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "host": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "options": str(envs.load("valve", image_size=None).config.options),
    }
    print(machine)
    print(
        f"{'task':<12} {'contacts':<8} {'column':<12} {'batch':>6} {'steps/s':>12} {'latency ms':>11} {'compile s':>10}"
    )
    results = []
    for task in args.tasks:
        for batch in args.batch_sizes:
            for column in args.columns:
                if column == "mjx" and args.mjx_max_batch is not None and batch > args.mjx_max_batch:
                    continue
                for contacts in args.contacts:  # innermost, so the contact sets' cells run back to back
                    r = measure(task, contacts, column, batch, args.min_time)
                    results.append(r)
                    compile_s = f"{r['compile_s']:.1f}" if "compile_s" in r else "-"
                    print(
                        f"{task:<12} {contacts:<8} {column:<12} {batch:>6} {r['control_steps_per_s']:>12,.0f} "
                        f"{r['latency_ms']:>11.3f} {compile_s:>10}",
                        flush=True,
                    )
                    if args.out:  # after every cell, so a run cut short keeps what it measured
                        with open(args.out, "w") as f:
                            json.dump({"machine": machine, "results": results}, f, indent=2)
    if len(args.contacts) > 1:
        print(f"latency relative to {args.contacts[0]}:", *contact_costs(results, args.contacts), sep="\n")


if __name__ == "__main__":
    main()
