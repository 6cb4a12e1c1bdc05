"""How close to its goal the claw can bring the free object in one turn from a wall or a corner.

python -m envs.recover [--steps 50] [--population 96] [--elites 10] [--iterations 6] [--knots 10]
    [--seed 0] [--out FILE.json]

Reset-free runs leave the object against the walls (`python -m envs.drift`); whether a policy can
bring it back is a property of the physics before it is one of a learner. From each start (the
object lying 1 mm clear of one or two walls, the claw in its reset pose) the cross-entropy method
searches open-loop action sequences of one turn (`--steps`), piecewise constant over `--knots`
pieces, for the lowest evaluation measure at the turn's end. Per start: the measure and the
distance from the goal's position where the object lies, then at the turn's end for the best and
the median sequence of the first draw (standard normal pieces clipped to the action range: what
random actions reach) and for the best sequence of the whole search.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import free_object
from envs.report import report

GAP = 0.001  # m between the object's nearest prong end and each wall it lies against
# (yaw, x side, y side): against one wall or two (a corner); the first is the goal's yaw in the corner
# a learner's object was found to sit in.
STARTS = (
    (free_object.GOAL[2], 1, 1),
    (0.0, -1, -1),
    (0.0, 1, 0),
    (math.pi / 2, 0, -1),
)


def against_walls(yaw: float, x_side: int, y_side: int, gap: float = GAP) -> np.ndarray:
    """The object's (x, y, yaw) lying `gap` clear of the wall on each nonzero side (-1 or +1) of x
    and of y, and centred along an axis whose side is 0."""
    angles = yaw + 2 * math.pi * np.arange(3) / 3
    reach = free_object.WALL_FACE - free_object.PRONG_RADIUS - gap
    pose = [0.0, 0.0, yaw]
    for axis, (side, along) in enumerate(((x_side, np.cos(angles)), (y_side, np.sin(angles)))):
        if side:
            pose[axis] = side * (reach - free_object.PRONG_TIP_RADIUS * np.max(side * along))
    return np.array(pose, np.float32)


def make_rollout(env: envs.Env, steps: int):
    """(start, actions [P, steps, 9]) -> (evaluation measure, distance from the goal's position) at
    the end of each of the P sequences, from `start` with the claw in its reset pose."""

    def rollout(start, actions):
        states = jax.vmap(lambda key: env.reset_to(key, start))(jax.random.split(jax.random.key(0), actions.shape[0]))
        states, _ = jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a), None), states, jnp.swapaxes(actions, 0, 1))
        distance = jnp.linalg.norm(states.metrics["object_pose"][:, :2] - free_object.GOAL[:2], axis=-1)
        return states.metrics["eval_measure"], distance

    return jax.jit(rollout)


def expand(knots: np.ndarray, steps: int) -> np.ndarray:
    """[P, K, 9] piece values -> [P, steps, 9] actions in [-1, 1], each piece held steps / K steps."""
    return np.clip(np.repeat(knots, steps // knots.shape[1], axis=1), -1.0, 1.0).astype(np.float32)


def search(rollout, start: np.ndarray, args: argparse.Namespace, rng: np.random.Generator) -> dict:
    """The cross-entropy method from `start`: a row of what random and searched sequences reach."""
    mean = np.zeros((args.knots, envs.Env.action_size))
    std = np.ones_like(mean)
    best = (math.inf, math.inf)
    for iteration in range(args.iterations):
        knots = mean + std * rng.standard_normal((args.population, *mean.shape))
        measure, distance = map(np.asarray, rollout(jnp.asarray(start), jnp.asarray(expand(knots, args.steps))))
        order = np.argsort(measure)
        if iteration == 0:
            first = {
                "random best measure": float(measure[order[0]]),
                "random median measure": float(np.median(measure)),
                "random best distance (m)": float(distance[order[0]]),
            }
        best = min(best, (float(measure[order[0]]), float(distance[order[0]])))
        elite = knots[order[: args.elites]]
        mean, std = elite.mean(0), elite.std(0) + 0.05  # the floor keeps the search from collapsing
    left_alone = free_object.measures_toward(free_object.object_qpos(jnp.asarray(start)), free_object.GOAL)
    return {
        "start": [round(float(v), 4) for v in start],
        "start measure": float(left_alone["eval_measure"]),
        "start distance (m)": float(np.linalg.norm(start[:2] - free_object.GOAL[:2])),
        **first,
        "searched best measure": best[0],
        "searched best distance (m)": best[1],
    }


def cell(name: str, value) -> str:
    return str(value) if name == "start" else f"{value:.3f}"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=50, help="env steps of a sequence (one turn)")
    parser.add_argument("--population", type=int, default=96, help="sequences per iteration")
    parser.add_argument("--elites", type=int, default=10, help="best sequences the next draw is fitted to")
    parser.add_argument("--iterations", type=int, default=6)
    parser.add_argument("--knots", type=int, default=10, help="pieces of constant action per sequence")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="also write the rows to this JSON file")
    args = parser.parse_args(argv)
    if min(args.steps, args.population, args.elites, args.iterations, args.knots) < 1:
        parser.error("--steps, --population, --elites, --iterations and --knots must be >= 1")
    if args.elites > args.population:
        parser.error(f"--elites ({args.elites}) must be at most --population ({args.population})")
    if args.steps % args.knots:
        parser.error(f"--steps ({args.steps}) must be a multiple of --knots ({args.knots})")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    env = envs.load("free_object", image_size=None, num_envs=args.population)
    rollout = make_rollout(env, args.steps)
    rng = np.random.default_rng(args.seed)
    rows = [search(rollout, against_walls(*start), args, rng) for start in STARTS]
    title = f"free_object: the cross-entropy method over {args.steps}-step action sequences, {args.population} a draw"
    report(title, rows, cell, args)


if __name__ == "__main__":
    main(sys.argv[1:])
