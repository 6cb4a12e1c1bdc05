"""Where a reset-free task goes under uniform random actions from its training start, with no learner.

python -m envs.drift --task free_object [--envs 8] [--steps 8000] [--window 1000] [--seed 0]
    [--turn-length 50 --finger-reset 15] [--out FILE.json]

A reset-free learner collects its first data this way, and whatever its policies do later starts
from where this leaves the object. `--finger-reset K` commands the claw's reset pose for K steps
before every turn of `--turn-length` steps, as the iteration's `handover_finger_reset` does (those
steps are not counted). Per window of env steps, mean over the envs: the task's
evaluation measure and the share of steps it counts as success; for the free object also the
object's distance from the arena's centre (the goal's position), the share of steps within 3 cm of
it and the share with a prong within 5 mm of a wall.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

import envs
from envs import free_object
from envs.env import reset_fingers
from envs.report import report

NEAR_CENTRE = 0.03  # m
COLUMNS = (
    "evaluation measure",
    "success",
    "distance from centre (m)",
    "within 3 cm of centre",
    "at a wall",
)


def step_measures(task: str, metrics: dict) -> dict[str, jax.Array]:
    """What one step counts, from the env's metrics (one env's)."""
    measures = {"evaluation measure": metrics["eval_measure"], "success": metrics["success"].astype(jnp.float32)}
    if task == "free_object":
        where = free_object.diagnostics(metrics)  # the goal lies at the arena's centre
        measures["distance from centre (m)"] = where["goal_distance"]
        measures["within 3 cm of centre"] = (where["goal_distance"] < NEAR_CENTRE).astype(jnp.float32)
        measures["at a wall"] = where["at_wall"]
    return measures


def make_window(env: envs.Env, window: int, turn_length: int, finger_reset: int):
    """A jitted window of `window` random-action steps, in turns of `turn_length`, over a batch of
    envs: (states, key) -> (states, each measure's mean over the window's steps and the envs)."""

    def step(states, key):
        actions = jax.random.uniform(key, (states.obs["claw_qpos"].shape[0], env.action_size), minval=-1.0, maxval=1.0)
        states = jax.vmap(env.step)(states, actions)
        return states, jax.vmap(lambda m: step_measures(env.task.name, m))(states.metrics)

    def turn(states, key):
        return jax.lax.scan(step, reset_fingers(env, states, finger_reset), jax.random.split(key, turn_length))

    def run(states, key):
        states, measures = jax.lax.scan(turn, states, jax.random.split(key, window // turn_length))
        return states, jax.tree.map(jnp.mean, measures)

    return jax.jit(run)


def drift(
    task: str, num_envs: int, steps: int, window: int, seed: int, turn_length: int = 50, finger_reset: int = 0
) -> list[dict]:
    """One row a window: its last env step and each measure's mean over the window."""
    env = envs.load(task, image_size=None, num_envs=num_envs)
    key_reset, key_actions = jax.random.split(jax.random.key(seed))
    states = jax.vmap(env.reset)(jax.random.split(key_reset, num_envs))
    run_window = make_window(env, window, turn_length, finger_reset)
    rows = []
    for end in range(window, steps + 1, window):
        key_actions, key = jax.random.split(key_actions)
        states, means = run_window(states, key)
        rows.append({"env steps": end} | {name: float(means[name]) for name in COLUMNS if name in means})
    return rows


def cell(name: str, value) -> str:
    return f"{value:,}" if name == "env steps" else f"{value:.3f}"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="free_object", choices=list(envs.TASKS))
    parser.add_argument("--envs", type=int, default=8)
    parser.add_argument("--steps", type=int, default=8000, help="env steps per env")
    parser.add_argument("--window", type=int, default=1000, help="env steps a row averages")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--turn-length", type=int, default=50, help="env steps between finger resets")
    parser.add_argument("--finger-reset", type=int, default=0, help="steps of the claw's reset pose before every turn")
    parser.add_argument("--out", type=Path, help="also write the rows to this JSON file")
    args = parser.parse_args(argv)
    if min(args.envs, args.steps, args.window, args.turn_length) < 1 or args.finger_reset < 0:
        parser.error("--envs, --steps, --window and --turn-length must be >= 1, --finger-reset >= 0")
    if args.steps % args.window or args.window % args.turn_length:
        parser.error(
            f"--steps ({args.steps}) must be a multiple of --window ({args.window}), "
            f"and --window of --turn-length ({args.turn_length})"
        )
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    rows = drift(args.task, args.envs, args.steps, args.window, args.seed, args.turn_length, args.finger_reset)
    reset = f", {args.finger_reset} steps of finger reset every {args.turn_length}" if args.finger_reset else ""
    title = f"{args.task}: {args.envs} envs, uniform random actions from the training start, reset-free{reset}"
    report(title, rows, cell, args)


if __name__ == "__main__":
    main(sys.argv[1:])
