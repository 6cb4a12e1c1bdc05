"""Goal examples for VICE, random-state images for the VAE, and a user's own goal photos.

* ``make_goal_examples(task, key, n, goal=None)``: simulated observations of success, collected the
  way the authors collected theirs (paper section 4.7, facts section 4.7); toward the task's goal,
  or toward any object state such as a reset controller's ``task.reset_goals[i]``.
* ``make_random_state_images(task, key, n)``: observations of random states, for VAE pretraining.
* ``save_examples`` / ``load_examples``: the same batches as ``.npz``, checked on load.
* ``load_goal_images(folder, size)``: the real-robot path, where goal images are all a user
  provides: every PNG or JPEG in a folder, centre-cropped to a square and resized with
  anti-aliasing; a file that is not a readable 3-channel image stops it with one error naming
  every such file.
"""

from __future__ import annotations

import operator
import os
import zipfile
import zlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image, UnidentifiedImageError
from tqdm import tqdm

import envs
from envs import beads, dclaw
from envs.env import Env, State
from envs.task import Task, angle_distance

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


class GoalImageError(ValueError):
    """A goal-image folder that cannot be used as it is; the message names each bad file."""


def _read_rgb(path: Path, size: int) -> np.ndarray:
    """uint8 (size, size, 3) from one image file; raises GoalImageError with the reason."""
    if path.suffix.lower() not in IMAGE_SUFFIXES:
        raise GoalImageError(f"{path}: not a PNG or JPEG file (expected one of {', '.join(IMAGE_SUFFIXES)})")
    try:
        with Image.open(path) as image:
            image.load()
            bands = image.getbands()
            if len(bands) != 3:
                raise GoalImageError(
                    f"{path}: {len(bands)} channel(s) ({image.mode}), expected 3 (RGB); convert it to RGB"
                )
            image = image.convert("RGB")
    except (UnidentifiedImageError, OSError, SyntaxError) as error:
        raise GoalImageError(f"{path}: unreadable or corrupt image ({error})") from None
    return centre_square(image, size)


def centre_square(image: Image.Image, size: int) -> np.ndarray:
    """uint8 (size, size, 3): the largest centred square of `image`, resized with anti-aliasing;
    how goal photos and camera frames alike become observations."""
    side = min(image.size)
    left, top = (image.width - side) // 2, (image.height - side) // 2
    square = image.crop((left, top, left + side, top + side))
    return np.asarray(square.resize((size, size), Image.Resampling.LANCZOS, reducing_gap=3.0), np.uint8)


def load_goal_images(folder: str | Path, size: int = 32) -> np.ndarray:
    """uint8 (n, size, size, 3) from every image of ``folder``, in file-name order.

    Hidden files (names starting with '.') and sub-folders are ignored; any other file must be
    a readable PNG or JPEG with 3 channels, or the whole load fails with one GoalImageError
    naming every bad file."""
    folder = Path(folder)
    if not folder.is_dir():
        raise GoalImageError(f"{folder}: not a folder of goal images")
    paths = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    if not paths:
        raise GoalImageError(f"{folder}: no goal images (PNG or JPEG) found")
    images, problems = [], []
    for path in paths:
        try:
            images.append(_read_rgb(path, size))
        except GoalImageError as error:
            problems.append(str(error))
    if problems:
        listing = "\n  ".join(problems)
        raise GoalImageError(f"{len(problems)} bad goal image file(s) in {folder}:\n  {listing}")
    return np.stack(images)


# The authors' thresholds for keeping a state as a goal example (tighter than, or as tight as,
# each task's success test, which an example must also pass): valve and free-object yaw within
# 0.15 rad, free-object position within 3.5 cm, every bead within 1.5 cm, all of `goal`.
def _near_goal(task: Task, measures: dict[str, jax.Array], goal: jax.Array) -> jax.Array:
    """Which states, given their `measures_toward(.., goal)`, pass those thresholds."""
    if task.name == "valve":
        return measures["eval_measure"] < 0.15
    if task.name == "beads":
        return jnp.all(jnp.abs(measures["bead_positions"] - beads.NOMINAL_X - goal) < 0.015, axis=-1)
    pose = measures["object_pose"]
    position_error = jnp.linalg.norm(pose[..., :2] - goal[:2], axis=-1)
    return (position_error < 0.035) & (angle_distance(pose[..., 2], goal[2]) < 0.15)


def _goal_or_default(task: Task, goal: np.ndarray | None) -> np.ndarray:
    """`goal` as a float32 object state (the task's goal when None), its shape checked."""
    goal = task.goal if goal is None else np.asarray(goal, np.float32)
    if goal.shape != (task.object_state_size,):
        raise ValueError(
            f"{task.name}: a goal is an object state of shape ({task.object_state_size},), got {goal.shape}"
        )
    return goal


HOLD_STEPS = 4  # each random claw command is held this many control steps
DECISIONS = 25  # commands per rollout
# Decisions of every rollout per call of the rollouts' program: a bar moves between calls, and the
# calls run the same scan steps on the same batch as one call of all 25 would.
DECISIONS_PER_CALL = 5


def _random_claw_rollouts(env: Env, decisions_per_call: int = DECISIONS_PER_CALL):
    """`rollouts(key, starts, done=None)`: from each start, DECISIONS random claw commands held
    HOLD_STEPS steps each (the authors' way of varying the fingers); the state after every command,
    (starts, DECISIONS, ...). It calls `done(states)` with the number of states made after each call
    of `decisions_per_call` decisions. Jitted once: later calls with as many starts compile nothing."""

    def first(key, start):
        key_reset, key_actions = jax.random.split(key)
        commands = jax.random.uniform(key_actions, (DECISIONS, env.action_size), minval=-1, maxval=1)
        return env.reset_to(key_reset, start), commands

    def decide(state, command):
        state = jax.lax.fori_loop(0, HOLD_STEPS, lambda _, s: env.step(s, command), state)
        return state, state

    begin = jax.jit(lambda key, starts: jax.vmap(first)(jax.random.split(key, starts.shape[0]), starts))
    go_on = jax.jit(jax.vmap(lambda state, commands: jax.lax.scan(decide, state, commands)))

    def rollouts(key, starts, done=lambda states: None):
        state, commands = begin(key, starts)
        parts = []
        for decision in range(0, DECISIONS, decisions_per_call):
            state, states = go_on(state, commands[:, decision : decision + decisions_per_call])
            parts.append(states)
            done(starts.shape[0] * min(decisions_per_call, DECISIONS - decision))
        return jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=1), *parts)

    return rollouts


def _bar(total: int, desc: str, unit: str, progress: bool) -> tqdm:
    """A bar of `total` units, as `r3l_jax.run_log.bar` draws them (the envs import nothing of the
    learning system): with `progress`, shown where stderr is a terminal (tqdm's `disable=None`), so
    that a log file gets none of its redrawn lines."""
    disable = None if progress else True
    return tqdm(total=total, desc=desc, unit=unit, dynamic_ncols=True, mininterval=1.0, disable=disable)


def _flatten(states: State, chosen: np.ndarray) -> State:
    """Rows `chosen` of states batched as (rollouts, decisions, ...)."""
    return jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:])[chosen], states)


def goal_states(
    env: Env,
    key: jax.Array,
    n: int,
    goal: np.ndarray | None = None,
    max_rollouts: int = 4096,
    progress: bool = False,
) -> State:
    """`n` states of success toward `goal` (an object state; default the task's goal), collected
    as the authors collected goal examples: the object started near the goal (valve +-0.05 rad,
    free object +-1 cm and +-0.05 rad, beads +-1 cm), the claw driven by random held commands,
    and every state kept whose object is still within the authors' goal thresholds of `goal` and
    passes the task's success test toward it. The states' own metrics measure toward the task's goal.
    `progress`: a bar of the examples kept."""
    goal = _goal_or_default(env.task, goal)
    jitter = {"valve": 0.05, "beads": 0.01, "free_object": np.array([0.01, 0.01, 0.05])}[env.name]
    measure = jax.jit(jax.vmap(lambda qpos: env.task.measures_toward(qpos[dclaw.NUM_JOINTS :], goal)))
    rollouts = max(1, -(-2 * n // DECISIONS))
    run = _random_claw_rollouts(env)
    # Batches of one size, so the rollout compiles once however many it takes.
    kept, kept_count = [], 0
    batches = max(1, max_rollouts // rollouts)
    with _bar(n, f"{env.name} goal examples", "example", progress) as bar:
        for _ in range(batches):
            key, key_starts, key_rollouts, key_pick = jax.random.split(key, 4)
            noise = jax.random.uniform(key_starts, (rollouts, env.task.object_state_size), minval=-1, maxval=1)
            states = run(key_rollouts, goal + noise * jitter)
            measures = measure(states.physics.qpos.reshape(-1, states.physics.qpos.shape[-1]))
            keep = np.flatnonzero(np.asarray(_near_goal(env.task, measures, goal) & measures["success"]))
            kept.append(_flatten(states, keep))
            kept_count += keep.size
            bar.update(min(kept_count, n) - bar.n)
            if kept_count >= n:
                chosen = np.asarray(jax.random.choice(key_pick, kept_count, (n,), replace=False))
                return jax.tree.map(operator.itemgetter(chosen), jax.tree.map(lambda *xs: jnp.concatenate(xs), *kept))
    raise RuntimeError(
        f"{env.name}: only {kept_count} examples near goal {goal.tolist()} in {batches * rollouts * DECISIONS} states"
    )


def random_states(env: Env, key: jax.Array, n: int, per_rollout: int = 1, progress: bool = False) -> State:
    """`n` random states: the object drawn from the task's start distribution, the fingers moved
    by random held commands, and the states after `per_rollout` distinct decisions of each rollout
    kept, chosen at random. Every choice of `per_rollout` gives each state the same distribution;
    more per rollout costs fewer physics steps per state but keeps fewer independent starts.
    `DECISIONS` keeps every state of each rollout, as the authors kept every step of their
    25-step random trajectories for the VAE (facts section 4.5). `progress`: a bar of the states
    simulated."""
    if not 1 <= per_rollout <= DECISIONS:
        raise ValueError(f"per_rollout must be in [1, {DECISIONS}], got {per_rollout}")
    rollouts = -(-n // per_rollout)
    key_starts, key_rollouts, key_pick = jax.random.split(key, 3)
    starts = jax.vmap(env.task.sample_start)(jax.random.split(key_starts, rollouts))
    with _bar(rollouts * DECISIONS, f"{env.name} random states", "state", progress) as bar:
        states = _random_claw_rollouts(env)(key_rollouts, starts, bar.update)
    pick = jax.vmap(lambda k: jax.random.permutation(k, DECISIONS)[:per_rollout])(jax.random.split(key_pick, rollouts))
    chosen = np.arange(rollouts)[:, None] * DECISIONS + np.asarray(pick)
    return _flatten(states, chosen.reshape(-1)[:n])


def observation_batch(states: State, pixel_env: Env) -> dict[str, np.ndarray]:
    """What a learner sees of a batch of states: pixels (rendered by `pixel_env`), claw_qpos,
    last_action, and state_obs for the state-observation ablation."""
    pixels = jax.jit(jax.vmap(pixel_env.render))(states.physics.qpos)
    return {
        name: np.asarray(x)
        for name, x in {"pixels": pixels, **states.obs, "state_obs": states.metrics["state_obs"]}.items()
    }


def _envs(task: str, overrides: dict) -> tuple[Env, Env]:
    """The task without pixels, to simulate, and with them, to render only the states kept."""
    return envs.load(task, **{**overrides, "image_size": None}), envs.load(task, **overrides)


def make_goal_examples(
    task: str, key: jax.Array, n: int = 200, goal: np.ndarray | None = None, progress: bool = False, **env_overrides
) -> dict[str, np.ndarray]:
    """`n` observations of success toward `goal` (default the task's goal; see `goal_states`) as
    numpy arrays with n rows; `progress` shows a bar of the examples kept."""
    env, pixel_env = _envs(task, env_overrides)
    return observation_batch(goal_states(env, key, n, goal, progress=progress), pixel_env)


def make_random_state_images(
    task: str, key: jax.Array, n: int, per_rollout: int = DECISIONS, progress: bool = False, **env_overrides
) -> dict[str, np.ndarray]:
    """`n` observations of random states (see `random_states`; by default every state of each
    rollout, as the authors made theirs), for VAE pretraining; the last entries of `state_obs`
    (the object's features) label them for probes. `progress` shows a bar of the states simulated."""
    env, pixel_env = _envs(task, env_overrides)
    return observation_batch(random_states(env, key, n, per_rollout, progress), pixel_env)


def save_examples(path: str | Path, examples: dict[str, np.ndarray]) -> Path:
    """`examples` as `path` (.npz), written to a temporary file and renamed: a crash or a failed
    write leaves the old file or the new, never a part of one."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.partial")
    try:
        with open(tmp, "wb") as f:  # a file object: np.savez would add ".npz" to a name
            np.savez_compressed(f, **examples)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def load_examples(path: str | Path, task: str, image_size: int = 32) -> dict[str, np.ndarray]:
    """The observation batch saved by `save_examples`, checked against what `task` observes."""
    expected = {
        "pixels": ((image_size, image_size, 3), np.uint8),
        "claw_qpos": ((9,), np.float32),
        "last_action": ((9,), np.float32),
        "state_obs": ((envs.load(task, physics="c", image_size=None).state_obs_size,), np.float32),
    }
    try:
        with np.load(path) as stored:
            examples = {name: stored[name] for name in stored.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as error:  # a damaged or cut file
        raise GoalImageError(f"{path}: not a readable .npz of examples ({error})") from None
    problems = [f"missing {name}" for name in expected if name not in examples]
    for name, (shape, dtype) in expected.items():
        if name in examples and (examples[name].shape[1:] != shape or examples[name].dtype != dtype):
            problems.append(
                f"{name} is {examples[name].dtype}{list(examples[name].shape)}, "
                f"expected {np.dtype(dtype)}[n, {', '.join(map(str, shape))}]"
            )
    counts = {len(examples[name]) for name in expected if name in examples}
    if len(counts) > 1:
        problems.append(f"the arrays hold different numbers of examples: {sorted(counts)}")
    if problems:
        raise GoalImageError(f"{path}: not {task} examples at {image_size}x{image_size}: " + "; ".join(problems))
    return examples
