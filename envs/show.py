"""Pictures to look at: PNG grids of what the renderer makes of states, at the policy's size
(upscaled, nearest, so each pixel shows) and at 256x256 from the same camera.

    python -m envs.show --task free_object --out DIR [--states 8] [--size 32]
        random states, goal examples and every evaluation start of a task
    python -m envs.show --scene MODULE:FUNCTION --out DIR
        random configurations of any primitive-geom scene
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import mujoco
import numpy as np
from PIL import Image

import envs
from envs import goals
from envs.render import make_renderer
from envs.render_check import load_scene, random_qpos
from envs.video import upscale

LARGE_SIZE = 256


def image_grid(images: np.ndarray, columns: int, gap: int = 2) -> np.ndarray:
    """uint8 (n, H, W, 3) images tiled row by row, ``gap`` white pixels apart."""
    n, height, width, _ = images.shape
    rows = -(-n // columns)
    grid = np.full((rows * (height + gap) - gap, columns * (width + gap) - gap, 3), 255, np.uint8)
    for i, image in enumerate(images):
        top, left = (i // columns) * (height + gap), (i % columns) * (width + gap)
        grid[top : top + height, left : left + width] = image
    return grid


def render_random_states(mj_model: mujoco.MjModel, render, n: int, seed: int = 0) -> np.ndarray:
    """uint8 images of ``n`` random configurations (``random_qpos``) through ``render``."""
    rng = np.random.default_rng(seed)
    mj_data = mujoco.MjData(mj_model)
    poses = []
    for _ in range(n):
        mj_data.qpos[:] = random_qpos(rng, mj_model)
        mujoco.mj_kinematics(mj_model, mj_data)
        poses.append((mj_data.geom_xpos.astype(np.float32), mj_data.geom_xmat.astype(np.float32)))
    geom_xpos, geom_xmat = (np.stack(x) for x in zip(*poses, strict=True))
    return np.asarray(jax.jit(jax.vmap(render))(geom_xpos, geom_xmat))


def write_pictures(scene: str, out: Path, states: int = 8, size: int = 32, seed: int = 0) -> list[Path]:
    """Writes ``<scene>_<size>px.png`` and ``<scene>_256px.png`` (the same states) into ``out``."""
    mj_model, camera = load_scene(scene)
    out.mkdir(parents=True, exist_ok=True)
    name = scene.rpartition(":")[2]
    paths = []
    for resolution, supersample, scale in [(size, 4, LARGE_SIZE // size), (LARGE_SIZE, 1, 1)]:
        render = make_renderer(mj_model, camera, resolution, supersample)
        images = render_random_states(mj_model, render, states, seed)
        path = out / f"{name}_{resolution}px.png"
        Image.fromarray(image_grid(upscale(images, max(scale, 1)), columns=min(states, 4))).save(path)
        paths.append(path)
    return paths


def task_states(task: str, states: int, seed: int) -> dict[str, np.ndarray]:
    """qpos batches of a task worth looking at: random states, goal examples, evaluation starts."""
    env = envs.load(task, physics="c", image_size=None)
    key_random, key_goal = jax.random.split(jax.random.key(seed))
    eval_starts = jax.vmap(env.reset_to)(jax.random.split(key_goal, len(env.eval_starts)), env.eval_starts)
    return {
        "random_states": np.asarray(goals.random_states(env, key_random, states).physics.qpos),
        "goal_examples": np.asarray(goals.goal_states(env, key_goal, states).physics.qpos),
        "eval_starts": np.asarray(eval_starts.physics.qpos),
    }


def write_task_pictures(task: str, out: Path, states: int = 8, size: int = 32, seed: int = 0) -> list[Path]:
    """Writes ``<task>_<kind>_<size>px.png`` and ``<task>_<kind>_256px.png`` for each kind of
    `task_states`, the same states at both sizes."""
    out.mkdir(parents=True, exist_ok=True)
    env = envs.load(task, physics="c", image_size=None)
    paths = []
    for kind, qpos in task_states(task, states, seed).items():
        poses = jax.jit(jax.vmap(env.geom_poses))(qpos)
        for resolution, supersample in [(size, 4), (LARGE_SIZE, 1)]:
            render = make_renderer(env.mj_model, env.task.camera, resolution, supersample)
            images = np.asarray(jax.jit(jax.vmap(render))(*poses))
            path = out / f"{task}_{kind}_{resolution}px.png"
            grid = image_grid(upscale(images, max(LARGE_SIZE // resolution, 1)), columns=min(len(images), 4))
            Image.fromarray(grid).save(path)
            paths.append(path)
    return paths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--task", choices=list(envs.TASKS))
    source.add_argument("--scene", help="MODULE:FUNCTION returning (MjModel, Camera)")
    parser.add_argument("--states", type=int, default=8)
    parser.add_argument("--size", type=int, default=32, choices=[16, 32, 64])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.states < 1:
        parser.error("--states must be >= 1")
    if args.scene:
        paths = write_pictures(args.scene, args.out, args.states, args.size, args.seed)
    else:
        paths = write_task_pictures(args.task or "free_object", args.out, args.states, args.size, args.seed)
    for path in paths:
        print(path)


if __name__ == "__main__":
    main()
