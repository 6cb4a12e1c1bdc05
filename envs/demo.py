"""Steps the three reset-free D'Claw tasks under jit, vmap and scan with the scripted finger gait.

python -m envs.demo [--envs 4] [--steps 100] [--physics auto]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import scripted


def run(task: str, num_envs: int, steps: int, physics: str) -> None:
    env = envs.load(task, physics=physics, num_envs=num_envs)
    starts = jnp.asarray(env.eval_starts[np.arange(num_envs) % len(env.eval_starts)])
    keys = jax.random.split(jax.random.key(0), num_envs)
    states = jax.vmap(env.reset_to)(keys, starts)
    actions = jnp.asarray(np.repeat(scripted.finger_sweep(steps)[:, None], num_envs, axis=1))

    def step(states, actions):
        states = jax.vmap(env.step)(states, actions)
        return states, states.metrics["eval_measure"]

    program = jax.jit(lambda states, actions: jax.lax.scan(step, states, actions))
    start = time.perf_counter()
    final, measures = jax.block_until_ready(program(states, actions))
    elapsed = time.perf_counter() - start
    measures = np.asarray(measures)
    print(
        f"{task:<12} engine={env.engine:<3} {num_envs} envs x {steps} steps in {elapsed:5.1f} s (with compile); "
        f"evaluation measure: start {measures[0].mean():.3f} -> end {measures[-1].mean():.3f}; "
        f"successes at the end: {int(np.asarray(final.metrics['success']).sum())}/{num_envs}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envs", type=int, default=4)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--physics", default="auto", choices=["auto", "c", "mjx"])
    args = parser.parse_args()
    if args.envs < 1 or args.steps < 1:
        parser.error("--envs and --steps must be >= 1")
    print(f"JAX devices: {jax.devices()}")
    for task in envs.TASKS:
        run(task, args.envs, args.steps, args.physics)


if __name__ == "__main__":
    main()
