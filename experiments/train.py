"""Train one (task, method) with its seeds vmapped in one program, resumably.

    python -m experiments.train --task valve --method r3l --seeds 10 --out runs/x
    python -m experiments.train ... --resume                 # continue an interrupted run
    python -m experiments.train --out runs/x --resume        # the same, with the rest read from its config.json
    python -m experiments.train ... --goal-images photos/    # your own goal photos for VICE
    python -m experiments.train ... --vae-cache vaes/        # pretrain a VAE once for the methods that share it

The run directory holds `config.json` (the resolved config, and under `provenance` the commit and
library versions of each process that started or resumed the run), the cached goal examples and VAE
images, `metrics.jsonl` / `metrics.csv` (TensorBoard events too with the `tensorboard` extra),
`checkpoints/<env step>/` and, when the run is complete, `summary.json`. While a process trains in
it, `.lock` holds that process's pid, and another is refused. Ctrl-C or SIGTERM stops a run after
its cycle in flight, with a checkpoint of it, and prints the command that resumes it.

The seeds are spread over every visible device (`r3l_jax.sharding`), and over the hosts of a
multi-process run (`JAX_COORDINATOR_ADDRESS` set): all processes train, process 0 writes the files.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import functools
import hashlib
import json
import logging
import os
import shlex
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import goals as goal_data
from envs.video import write_video
from experiments import overrides
from experiments.profiles import (
    ADDED_FIELDS,
    EVALUATIONS_PER_RUN,
    PROFILES,
    REMOVED_FIELDS,
    RESUMABLE_CHANGES,
    RunConfig,
    evaluation_interval,
    make_run_config,
)
from r3l_jax import checkpoint, counters, methods, provenance, sharding, vae
from r3l_jax import iteration as it
from r3l_jax.config import CONV_DTYPES, VAE_ENCODER_HEADS
from r3l_jax.run_log import (
    MetricsWriter,
    Progress,
    bar,
    log_problem,
    named_in_errors,
    replace_file,
    show_messages,
    shown,
    timed_first_call,
)

CONFIG_FILE = "config.json"
SUMMARY_FILE = "summary.json"
# The key of config.json and summary.json that lists which code made the run: not a setting, so
# a resume neither compares it nor reads it (a run started at one commit may go on at another).
PROVENANCE = "provenance"
LOCK_FILE = ".lock"
# The layout of a VAE cache entry (`store_vae`); part of its identity, so a new layout never reads an old file.
VAE_CACHE_FORMAT = 1
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)

logger = logging.getLogger("r3l_jax")


class RunError(RuntimeError):
    """A run that cannot go on; the message says why. Nothing already written is touched."""


class Interrupted(Exception):
    """A run stopped by SIGINT or SIGTERM where it could stop whole; `where` says at which step."""

    def __init__(self, signum: int, where: str):
        super().__init__(f"{signal.Signals(signum).name}: {where}")
        self.signum = signum


def directory_problem(path: Path) -> str | None:
    """Why this process cannot write in the directory `path` (made with its parents where missing), or None."""
    if path.exists():
        if not path.is_dir():
            return f"{path} is a file, not a directory"
        return None if os.access(path, os.W_OK | os.X_OK) else f"{path} is not writable"
    ancestor = next(p for p in path.absolute().parents if p.exists())
    if not ancestor.is_dir():
        return f"cannot make {path}: {ancestor} is a file"
    return None if os.access(ancestor, os.W_OK | os.X_OK) else f"cannot make {path}: {ancestor} is not writable"


def check_directory(path: Path) -> None:
    """RunError, before anything is written, if this process cannot write in the directory `path`."""
    problem = directory_problem(path)
    if problem:
        raise RunError(problem)


def holds_files(directory: Path) -> bool:
    """Whether `directory` exists and holds anything but the lock of the process in it."""
    return directory.exists() and any(p.name != LOCK_FILE for p in directory.iterdir())


def _locked(path: Path) -> int:
    """An open descriptor of `path` holding its exclusive flock; RunError naming the holder's pid when
    a live process has it (the kernel drops a flock when its holder dies, so a lock file that a killed
    process left holds nothing). A holder removes the file before it lets go: a process that opened
    the file just before that locks a file no one else sees, so it opens the new one."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise RunError(
                f"{path.parent} is in use by process {holder}: one process per run directory; "
                "wait for it to end, or stop it"
            ) from None
        with contextlib.suppress(FileNotFoundError):
            if os.path.samestat(os.fstat(fd), os.stat(path)):
                return fd
        os.close(fd)


@contextlib.contextmanager
def held(directory: Path):
    """`directory` (made if missing) held by this process until the block ends, through `directory/.lock`,
    which names the process's pid; RunError if another live process holds it. Only process 0 of a
    multi-process run, the one writing, takes it."""
    if not sharding.is_writer():
        yield
        return
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / LOCK_FILE
    fd = _locked(path)
    try:
        os.ftruncate(fd, 0)  # a killed holder's pid may be longer
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)  # while still locked: see `_locked`
        os.close(fd)


@contextlib.contextmanager
def stop_signals():
    """The SIGINT and SIGTERM this process gets inside the block, as a list of signal numbers that
    `train` reads: the first asks the run to stop after its cycle in flight, a second ends the
    process at once (the checkpoints already written stay whole: each is committed by a rename).

    Python runs a handler only between bytecodes, so not while XLA computes a cycle, but it writes
    the signal's number at once to the wakeup fd (`signal.set_wakeup_fd`): a thread reading that
    answers even then. Outside the main thread, where signals cannot be handled, the list stays empty.
    """
    received: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield received
        return
    read_end, write_end = os.pipe()
    os.set_blocking(write_end, False)

    def answer():
        while number := os.read(read_end, 1):
            signum = number[0]
            if signum not in STOP_SIGNALS:
                continue
            name = signal.Signals(signum).name
            if received:
                os.write(2, f"{name} again: exiting at once\n".encode())
                os._exit(128 + signum)
            received.append(signum)
            notice = f"{name}: stopping after the cycle in flight, with a checkpoint; a second signal exits at once\n"
            os.write(2, notice.encode())

    previous = {signum: signal.signal(signum, lambda *_: None) for signum in STOP_SIGNALS}
    previous_fd = signal.set_wakeup_fd(write_end)
    watcher = threading.Thread(target=answer, name="stop signals", daemon=True)
    watcher.start()
    try:
        yield received
    finally:
        signal.set_wakeup_fd(previous_fd)
        for signum, handler in previous.items():
            signal.signal(signum, signal.SIG_DFL if handler is None else handler)
        os.close(write_end)  # ends the watcher's read
        watcher.join()
        os.close(read_end)


def stop_asked(received: Sequence[int]) -> int | None:
    """The signal that stops the run now, or None: process 0's on every process, so that all of
    them save the same checkpoint."""
    return int(sharding.from_process_0(np.int32(received[0] if received else 0))) or None


def failed_file(error: OSError) -> str:
    """An OSError in one line: the file and what went wrong with it."""
    return f"{error.filename}: {error.strerror}" if error.filename and error.strerror else str(error)


def run_dict(config: RunConfig, seeds: int) -> dict:
    return {"seeds": seeds, **checkpoint.config_to_dict(config)}


def split_provenance(stored: dict) -> tuple[dict, list]:
    """A stored config.json as (the run's config, its provenance records); a run written before
    runs recorded their provenance has none."""
    config = dict(stored)
    history = config.pop(PROVENANCE, [])
    return config, history if isinstance(history, list) else [history]


def run_provenance(from_env_step: int) -> dict:
    """The provenance record of this process, which trains the run on from `from_env_step`."""
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    return provenance.provenance() | {"from_env_step": from_env_step, "started": started}


def write_config(run_dir: Path, wanted: dict, history: list[dict]) -> None:
    """The run's config.json: its config and its provenance records, if any (process 0 writes it)."""
    if sharding.is_writer():
        replace_file(run_dir / CONFIG_FILE, json.dumps(wanted | ({PROVENANCE: history} if history else {}), indent=2))


def checked_run_dir(run_dir: Path, wanted: dict, resume: bool, per_cycle: int) -> list[dict]:
    """Check `run_dir` against the run `wanted`, writing nothing; the provenance records stored there
    (none for a new run)."""
    stored_path = run_dir / CONFIG_FILE
    history = []
    if holds_files(run_dir):
        if not resume:
            raise RunError(f"{run_dir} already holds a run; pass --resume to continue it, or choose another --out")
        if not stored_path.exists():
            raise RunError(f"{run_dir} is not empty and has no {CONFIG_FILE}: not a run directory")
        try:
            stored = json.loads(stored_path.read_text())
        except json.JSONDecodeError as error:
            raise RunError(f"{stored_path} is unreadable: {error}") from error
        if not isinstance(stored, dict):
            raise RunError(f"{stored_path} does not hold a run's config")
        stored, history = split_provenance(stored)
        differences = checkpoint.config_differences(
            stored, wanted, ignore=RESUMABLE_CHANGES, added=ADDED_FIELDS, removed=REMOVED_FIELDS
        )
        if differences:
            raise RunError(f"{run_dir} was started with another config: " + "; ".join(differences))
        done = checkpoint.latest_step(run_dir)
        if done is not None and done > wanted["env_steps"]:
            raise RunError(f"{run_dir} has run {done} env steps already, more than --env-steps {wanted['env_steps']}")
        # Every cycle logs one record, after the one at step 0: a checkpoint's log holds each up to it.
        damage = None if done is None else log_problem(run_dir, range(0, done + 1, per_cycle))
        if damage:
            raise RunError(f"{damage} (checkpoint {done} needs a record of every cycle up to it); nothing was changed")
    return history


def prepare_run_dir(run_dir: Path, wanted: dict, history: list[dict]) -> None:
    """Make `run_dir` and write its config.json with the provenance records it held: the record of
    this process is added once the run has been restored, so a resume refused later leaves the file
    as it was."""
    sharding.barrier("run directory checked")  # so every process has looked before process 0 writes
    if sharding.is_writer():
        run_dir.mkdir(parents=True, exist_ok=True)
    write_config(run_dir, wanted, history)  # a resumed run's schedule replaces the old one


def cache_problem(path: Path, task: str, image_size: int, count: int) -> str | None:
    """What makes a cached batch of observations unusable (the file and why), or None."""
    try:
        examples = goal_data.load_examples(path, task, image_size)
    except goal_data.GoalImageError as error:
        return str(error)
    rows = len(examples["pixels"])
    return None if rows == count else f"{path}: {rows} examples, where the config makes {count}"


def cached(path: Path, make, config: RunConfig, count: int, trained_on: bool) -> dict[str, np.ndarray]:
    """The `count` observations in `path`, made and saved first (by process 0) if the file does not
    exist yet. A damaged file is made again, with a warning, from the config's seed, which makes the
    same arrays, unless the run's checkpoint has `trained_on` them: then RunError names it, untouched."""
    c = config.iteration
    if sharding.is_writer():
        problem = cache_problem(path, c.task, c.image_size, count) if path.exists() else None
        if problem and trained_on:
            raise RunError(
                f"{problem}; the run's checkpoint learned from it, so it was left as it is: "
                "put the file back, or start the run again in another --out"
            )
        if problem:
            logger.warning("%s; made again from the config's seed", problem)
        if problem or not path.exists():
            with named_in_errors(path):
                goal_data.save_examples(path, make())
    sharding.barrier(f"{path.name} written")
    return goal_data.load_examples(path, c.task, c.image_size)


def goal_photos(config: RunConfig, goal_images: str | None) -> np.ndarray | None:
    """The user's goal photos at the run's image size (None without --goal-images), read before
    anything is written."""
    if goal_images is None:
        return None
    c = config.iteration
    if c.method_spec.observation == "state":
        raise RunError(f"{c.method} classifies states; --goal-images gives photos, which it cannot read")
    return goal_data.load_goal_images(goal_images, c.image_size)


def goal_examples(
    run_dir: Path, config: RunConfig, photos: np.ndarray | None, resumed: bool, progress: bool
) -> it.GoalExamples:
    """Success examples for each classifier the method trains, cached in the run directory; `progress`
    shows a bar of each batch made."""
    c = config.iteration
    method = c.method_spec
    overrides = {
        "image_size": c.image_size,
        "physics": "c" if jax.default_backend() == "cpu" else c.physics,
        "contacts": c.contacts,
    }
    key = jax.random.key(config.seed + 1_000_003)

    def examples(role, name, goal):
        if role is None or role.extrinsic != "vice":
            return None
        if photos is not None and role.goal == "task":
            return {"pixels": jnp.asarray(photos)}
        made = cached(
            run_dir / f"{name}.npz",
            lambda: goal_data.make_goal_examples(
                c.task, key, config.goal_examples, goal=goal, progress=progress, **overrides
            ),
            config,
            config.goal_examples,
            trained_on=resumed,
        )
        return it.goal_observations(method, made)

    reset_goal = envs.TASKS[c.task].reset_goals[c.reset_goal]
    return it.GoalExamples(
        examples(method.forward, "goal_examples", None), examples(method.second, "reset_examples", reset_goal)
    )


def random_state_images(run_dir: Path, config: RunConfig, progress: bool = False) -> dict[str, np.ndarray]:
    """The observations of random states the VAE pretrains on, cached in the run directory."""
    c = config.iteration
    return cached(
        run_dir / "vae_images.npz",
        lambda: goal_data.make_random_state_images(
            c.task,
            jax.random.key(config.seed + 2_000_003),
            config.vae_images,
            image_size=c.image_size,
            progress=progress,
            contacts=c.contacts,
        ),
        config,
        config.vae_images,
        trained_on=False,  # read only by a run that starts at step 0: a checkpoint holds its VAE
    )


def vae_identity(config: RunConfig) -> dict:
    """Everything the pretrained VAE's parameters depend on: its images (task, size, contact model,
    count and seed) and its network and training. Methods that differ in nothing else share it."""
    c = config.iteration
    return {
        "format_version": VAE_CACHE_FORMAT,
        "task": c.task,
        "image_size": c.image_size,
        "contacts": c.contacts,
        "vae_images": config.vae_images,
        "vae_steps": config.vae_steps,
        "seed": config.seed,
        "vae": checkpoint.config_to_dict(c.learner.vae),
        "conv_impl": c.learner.conv_impl,
        "conv_dtype": c.learner.conv_dtype,
    }


def vae_cache_entry(cache: Path, config: RunConfig) -> Path:
    """The cache file of the VAE `config` pretrains: named by a digest of `vae_identity`."""
    identity = json.dumps(vae_identity(config), sort_keys=True).encode()
    return cache / f"vae-{config.iteration.task}-{hashlib.sha256(identity).hexdigest()[:16]}.msgpack"


def cached_vae(entry: Path, like: vae.VAEState) -> vae.VAEState | None:
    """The VAE stored in `entry` (None if there is none yet); a file that does not hold one is
    named in a RunError, untouched."""
    if not entry.exists():
        return None
    refused = f"{entry} does not hold this run's pretrained VAE"
    try:
        stored = flax.serialization.from_bytes(like, entry.read_bytes())
        same_shapes = jax.tree.all(jax.tree.map(lambda x, y: (x.shape, x.dtype) == (y.shape, y.dtype), stored, like))
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:
        raise RunError(f"{refused} ({error}); delete it to train the VAE again") from error
    if not same_shapes:
        raise RunError(f"{refused}: its arrays have other shapes; delete it to train the VAE again")
    return stored


def store_vae(entry: Path, config: RunConfig, state: vae.VAEState) -> None:
    """Write `state` to `entry` whole (a temporary file renamed into place), its identity beside it."""
    with named_in_errors(entry):
        entry.parent.mkdir(parents=True, exist_ok=True)
        replace_file(entry.with_suffix(".json"), json.dumps(vae_identity(config), indent=1, sort_keys=True))
        partial = entry.with_name(f".{entry.name}.{os.getpid()}")
        try:
            partial.write_bytes(flax.serialization.to_bytes(jax.device_get(state)))
            os.replace(partial, entry)
        finally:
            partial.unlink(missing_ok=True)


def share_vae(cache: Path, config: RunConfig, state: vae.VAEState) -> None:
    """Store a run's VAE (one seed's: every seed shares it) in `cache` if it holds none of its
    identity yet, so the methods that share it need not train it."""
    entry = vae_cache_entry(cache, config)
    if sharding.is_writer() and not entry.exists():
        store_vae(entry, config, state)
        logger.info("VAE of the run stored in %s", entry)


def pretrained_vae(
    run_dir: Path, config: RunConfig, iteration: it.Iteration, progress: bool, cache: Path | None = None
) -> vae.VAEState:
    """The frozen VAE every seed shares: trained on random-state images cached in the run directory,
    or read from `cache`, where a VAE trained with the same identity (`vae_identity`) was stored."""
    entry = None if cache is None else vae_cache_entry(cache, config)
    if entry is not None:
        stored = cached_vae(entry, jax.eval_shape(lambda: vae.init(iteration.networks.vae, jax.random.key(0))))
        if stored is not None:
            logger.info("VAE pretrained before, read from %s", entry)
            return sharding.from_process_0(stored)
    images = random_state_images(run_dir, config, progress)
    key_init, key_train = jax.random.split(jax.random.key(config.seed + 3_000_017))
    state = vae.init(iteration.networks.vae, key_init)
    state, history = vae.pretrain(
        iteration.networks.vae,
        iteration.learner,
        state,
        jnp.asarray(images["pixels"]),
        key_train,
        config.vae_steps,
        progress,
    )
    loss = history["vae/loss"]
    if not np.all(np.isfinite(loss)):
        raise RunError(f"VAE pretraining diverged (non-finite loss at step {int(np.argmin(np.isfinite(loss)))})")
    logger.info("VAE pretrained: loss %.1f -> %.1f", loss[0], loss[-1])
    if cache is not None:
        share_vae(cache, config, state)
    return sharding.from_process_0(state)


VIDEO_SIZE = 64


def write_videos(
    folder: Path, iteration: it.Iteration, states: it.RunState, count: int, key: jax.Array, progress: bool = False
) -> list[Path]:
    """GIFs of seed 0's task policy from the first `count` evaluation starts, rendered at 64x64
    from the task's camera (whatever the policy observed), one control step per frame; `progress`
    shows a bar of the GIFs."""
    starts = tuple(range(min(count, len(iteration.env.eval_starts))))
    if not starts:
        return []
    first_seed = iteration.placement.first_seed(states.train)  # seed 0 on process 0, the one writing
    viewer = envs.load(iteration.config.task, physics="c", image_size=VIDEO_SIZE)
    render = jax.jit(jax.vmap(viewer.render))  # one start's frames a call, so the bar moves per GIF
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    with bar(len(starts), "videos", "GIF", progress) as gifs:
        qpos = it.make_evaluation_trajectories(iteration, starts)(first_seed, key)  # [H + 1, starts, nq]
        for i, start in enumerate(starts):
            frames = np.asarray(render(qpos[:, i]))
            written.append(write_video(frames, folder / f"eval_start_{start}.gif", scale=2))
            gifs.update()
    return written


def nonfinite_learner(metrics: dict) -> str | None:
    """The first learner metric flagging a non-finite value, named with the seed, or None."""
    for name, value in metrics.items():
        if name.endswith("nonfinite") and np.any(value):
            return f"{name} (seed {int(np.argmax(np.asarray(value) > 0))})"
    return None


class _NoMetrics:
    """The metrics writer of a process that writes no files (all but process 0)."""

    def write(self, step: int, metrics: dict) -> None:
        pass


def metrics_writer(run_dir: Path, resume: bool, restored: int | None):
    """The run's metrics writer; resumed, its log cut back to the checkpoint `restored`, or emptied
    when there is none: then the run starts again from step 0 and logs every record again."""
    if not sharding.is_writer():
        return contextlib.nullcontext(_NoMetrics())
    if not resume:
        return MetricsWriter(run_dir)
    return MetricsWriter(run_dir, resume=True, truncate_after=-1 if restored is None else restored)


def seed_means(metrics: dict) -> dict:
    record = {name: float(np.mean(value)) for name, value in metrics.items()}
    for name in ("eval/measure", "eval/success", "forward/train/eval_measure", "forward/train/turn_end_measure"):
        if name in metrics:
            per_seed = np.asarray(metrics[name]).reshape(len(np.atleast_1d(metrics[name])), -1).mean(axis=1)
            record.update({f"{name}/seed_{i}": float(v) for i, v in enumerate(per_seed)})
    return record


def evaluation_every(config: RunConfig) -> int:
    """Env steps per seed between evaluations: `eval_every` rounded down to whole cycles (one at
    least), since a run is evaluated only where a cycle ends."""
    per_cycle = it.env_steps_per_cycle(config.iteration)
    return max(per_cycle, config.eval_every // per_cycle * per_cycle)


def evaluation_key(config: RunConfig) -> jax.Array:
    """The key every evaluation of the run folds its env step into: a stream of its own."""
    return jax.random.key(config.seed + 4_000_037)


def restored_states(
    run_dir: Path, iteration: it.Iteration, config: RunConfig, seeds: int, step: int | None = None
) -> tuple[it.RunState, int]:
    """The run's checkpoint at `step` (the newest when None), placed as `iteration` wants it."""
    place = iteration.placement
    uses_vae = config.iteration.method_spec.encoder == "vae"
    fresh_vae = (lambda: vae.init(iteration.networks.vae, jax.random.key(0))) if uses_vae else (lambda: None)
    like = jax.eval_shape(lambda keys: iteration.init(keys, place.per_seed(fresh_vae())), place.seed_keys(config.seed))
    wanted = run_dict(config, seeds)
    try:
        return checkpoint.restore(
            run_dir,
            place.restore_target(like),
            wanted,
            step=step,
            ignore=RESUMABLE_CHANGES,
            added=ADDED_FIELDS,
            removed=REMOVED_FIELDS,
        )
    except (checkpoint.CheckpointMismatch, checkpoint.CheckpointError, FileNotFoundError) as error:
        raise RunError(str(error)) from error


def train(
    config: RunConfig,
    seeds: int,
    run_dir: Path,
    resume: bool,
    goal_images: str | None,
    progress: bool = True,
    videos: int = 3,
    stop: Sequence[int] = (),
    vae_cache: Path | None = None,
) -> dict:
    """Train the run in `run_dir` (on from its last checkpoint with `resume`); its summary.

    `stop` holds the signals received so far (`stop_signals`): once it holds one, the run saves its
    last finished cycle and raises Interrupted. A failed write raises RunError naming the file, the
    checkpoints before it whole. Another process training in `run_dir` is refused (`held`). A VAE
    method reads its pretrained VAE from the folder `vae_cache` when one with its identity is there,
    and stores the one it trains there otherwise (`pretrained_vae`).
    """
    check_directory(run_dir)
    photos = goal_photos(config, goal_images)
    with held(run_dir):
        try:
            return train_in_held_dir(config, seeds, run_dir, resume, photos, progress, videos, stop, vae_cache)
        except OSError as error:
            last = checkpoint.latest_step(run_dir)
            kept = "there is no checkpoint yet" if last is None else f"checkpoint {last} is whole"
            raise RunError(f"{failed_file(error)}; {kept}, and --resume goes on once that is fixed") from error


def train_in_held_dir(
    config: RunConfig,
    seeds: int,
    run_dir: Path,
    resume: bool,
    photos: np.ndarray | None,
    progress: bool,
    videos: int,
    stop: Sequence[int],
    vae_cache: Path | None,
) -> dict:
    """`train`, in a run directory this process holds, with the user's goal photos read."""
    wanted = run_dict(config, seeds)
    per_cycle = it.env_steps_per_cycle(config.iteration)
    history = checked_run_dir(run_dir, wanted, resume, per_cycle)  # a run it cannot go on is refused before the build
    iteration = it.make_iteration(config.iteration, seeds)  # settings it cannot build are refused before a write
    place = iteration.placement
    prepare_run_dir(run_dir, wanted, history)
    restored = checkpoint.latest_step(run_dir) if resume else None
    show = progress and sharding.is_writer()  # process 0 alone draws
    examples = goal_examples(run_dir, config, photos, restored is not None, show)
    starts = len(iteration.env.eval_starts)
    evaluate = timed_first_call(
        it.make_evaluate(iteration, seeds), f"compiling the evaluation ({seeds} seeds x {starts} starts)", show
    )
    run_cycle = timed_first_call(iteration.cycle, f"compiling the training cycle ({seeds} seeds)", show)
    uses_vae = config.iteration.method_spec.encoder == "vae"
    if restored is not None:
        states, start = restored_states(run_dir, iteration, config, seeds, restored)
        if uses_vae and vae_cache is not None:
            share_vae(vae_cache, config, place.first_seed(states.train.vae))
    else:
        vae_state = pretrained_vae(run_dir, config, iteration, show, vae_cache) if uses_vae else None
        states, start = iteration.init(place.seed_keys(config.seed), place.per_seed(vae_state)), 0
    goals = place.everywhere(iteration.classifier_goals(examples, place.first_seed(states.train.vae)))
    history = [*history, run_provenance(start)]
    write_config(run_dir, wanted, history)

    eval_every = evaluation_every(config)
    eval_key = evaluation_key(config)
    cycles_done = start // per_cycle
    total_cycles = -(-config.env_steps // per_cycle)
    last_eval = None

    def evaluation(env_steps: int) -> dict:
        return place.to_host(evaluate(states, jax.random.fold_in(eval_key, env_steps)))

    with (
        metrics_writer(run_dir, resume, restored) as writer,
        Progress(total_cycles * per_cycle, initial=start, disable=shown(show)) as steps_bar,
    ):
        if start == 0:
            last_eval = evaluation(0)
            writer.write(0, seed_means(last_eval))
        if signum := stop_asked(stop):  # came while the run was being built
            where = "before its first cycle" if restored is None else f"at its checkpoint {restored}"
            raise Interrupted(signum, f"{run_dir} stopped {where}")
        wall = time.perf_counter()
        for cycle in range(cycles_done, total_cycles):
            states, metrics = run_cycle(states, goals)
            metrics = place.to_host(metrics)
            env_steps = (cycle + 1) * per_cycle
            broken = nonfinite_learner(metrics)
            if broken:
                raise RunError(
                    f"non-finite values in {broken} during the cycle ending at env step {env_steps}; "
                    f"the last good checkpoint ({checkpoint.latest_step(run_dir)}) is kept"
                )
            last_cycle = cycle + 1 == total_cycles
            if env_steps % eval_every == 0 or last_cycle:
                last_eval = evaluation(env_steps)
                metrics.update(last_eval)
            elapsed = time.perf_counter() - wall
            record = seed_means(metrics) | {"time/env_steps_per_s": (env_steps - start) * seeds / elapsed}
            writer.write(env_steps, record)
            signum = stop_asked(stop)
            if (cycle + 1) % config.checkpoint_every == 0 or last_cycle or signum:
                checkpoint.save(run_dir, env_steps, states, wanted)
            steps_bar.update(per_cycle, eval=f"{np.mean(last_eval['eval/measure']):.3f}" if last_eval else "-")
            if signum and not last_cycle:
                raise Interrupted(signum, f"{run_dir} stopped at env step {env_steps}, its checkpoint written")

    if last_eval is None:  # resumed at its last step: nothing left to train
        last_eval = evaluation(start)
    final_env_steps = counters.to_int(place.first_seed(states.train.env_steps))
    summary = {
        "task": config.iteration.task,
        "method": config.iteration.method,
        "seeds": seeds,
        "env_steps": final_env_steps,
        "eval_measure": np.asarray(last_eval["eval/measure"]).tolist(),
        "eval_success": np.asarray(last_eval["eval/success"]).tolist(),
        PROVENANCE: history,
    }
    if sharding.is_writer():
        with named_in_errors(run_dir / "videos"):
            write_videos(run_dir / "videos", iteration, states, videos, eval_key, show)
        replace_file(run_dir / SUMMARY_FILE, json.dumps(summary, indent=2))
    return summary


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """The options a single run and a sweep share (besides --seeds, whose default differs)."""
    parser.add_argument("--seed", type=int, help="the run's first key (default 0)")
    parser.add_argument("--videos", type=int, default=3, help="evaluation GIFs of the final policy (0: none)")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument(
        "--vae-cache",
        type=Path,
        metavar="DIR",
        help="a folder of pretrained VAEs: a run reads the one its settings train from it, or stores its own there",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="set any field of the run config by its dotted key in config.json (repeatable), "
        "e.g. iteration.turn_length=100 or iteration.learner.sac.hidden=256,256",
    )


def check_common_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    if args.seeds is not None and args.seeds < 1:
        parser.error(f"--seeds must be >= 1, got {args.seeds}")
    if args.videos < 0:
        parser.error(f"--videos must be >= 0, got {args.videos}")


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", choices=list(envs.TASKS))
    parser.add_argument("--method", choices=list(methods.METHODS))
    parser.add_argument("--seeds", type=int, help="seeds vmapped in one program (default 1)")
    parser.add_argument("--out", required=True, help="run directory (refused if it holds a run, unless --resume)")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out from its last checkpoint; without --task and --method, as its config.json says",
    )
    parser.add_argument("--profile", choices=("auto",) + PROFILES, help="default: auto")
    parser.add_argument("--goal-images", help="a folder of your own goal photos (PNG/JPEG) for the task's classifier")
    parser.add_argument("--env-steps", type=int, help="override the profile's env steps per seed")
    parser.add_argument(
        "--eval-every",
        type=int,
        help=f"env steps per seed between evaluations (default: {EVALUATIONS_PER_RUN} evaluations per run)",
    )
    parser.add_argument("--num-envs", type=int, help="environments per seed (default 1: one robot)")
    parser.add_argument("--program", choices=("cycle", "step"), help="one program per cycle (default) or per env step")
    parser.add_argument("--reset-goal", type=int, help="which reset state a reset controller learns toward")
    parser.add_argument("--replay-capacity", type=int, help="override the profile's transitions per replay buffer")
    parser.add_argument("--checkpoint-every", type=int, help="override the profile's cycles between checkpoints")
    parser.add_argument("--conv-dtype", choices=CONV_DTYPES, help="what the convs multiply (default float32)")
    parser.add_argument(
        "--vae-encoder-head",
        choices=VAE_ENCODER_HEADS,
        help="the VAE encoder's output: 'flatten' (the authors', default) or 'keypoints' (soft-argmax positions)",
    )
    add_common_arguments(parser)
    args = parser.parse_args(argv)
    check_common_arguments(parser, args)
    if (args.task is None) != (args.method is None) or (args.task is None and not args.resume):
        parser.error("--task and --method are required, but with --resume, which can read them from --out")
    if args.task is None and args.profile is not None:
        parser.error("--profile builds a new config; a run resumed from its config.json keeps its own")
    if args.reset_goal is not None and args.task is not None:
        count = len(envs.TASKS[args.task].reset_goals)
        if not 0 <= args.reset_goal < count:
            parser.error(f"--reset-goal must be in [0, {count - 1}] for {args.task}, got {args.reset_goal}")
    return args


def resolve_profile(profile: str | None) -> str:
    if profile not in (None, "auto"):
        return profile
    return "cpu" if jax.default_backend() == "cpu" else "paper"


# The flags that set one field of the run config each, by the field's dotted key.
FLAG_KEYS = {
    "env_steps": "env_steps",
    "eval_every": "eval_every",
    "checkpoint_every": "checkpoint_every",
    "seed": "seed",
    "num_envs": "iteration.num_envs",
    "program": "iteration.program",
    "reset_goal": "iteration.reset_goal",
    "replay_capacity": "iteration.replay_capacity",
    "conv_dtype": "iteration.learner.conv_dtype",
    "vae_encoder_head": "iteration.learner.vae.encoder_head",
}


def _settings(config: RunConfig, args: argparse.Namespace) -> dict:
    """{dotted key: value} of every flag given and every --set."""
    fixed = {key: f"use --{name.replace('_', '-')}" for name, key in FLAG_KEYS.items()}
    fixed |= {"iteration.task": "use --task", "iteration.method": "use --method"}
    fixed["iteration.learner.action_dim"] = "the claw's 9 joints set it"
    values = overrides.parse_settings(config, args.set, fixed)
    return values | {key: getattr(args, name) for name, key in FLAG_KEYS.items() if getattr(args, name) is not None}


def config_from_args(args: argparse.Namespace) -> RunConfig:
    """The profile's config for --task and --method, with the flags and --set applied."""
    config = make_run_config(resolve_profile(args.profile), args.task, args.method)
    values = _settings(config, args)
    if "env_steps" in values and "eval_every" not in values:
        values["eval_every"] = evaluation_interval(values["env_steps"])
    return overrides.with_values(config, values)


def stored_run(run_dir: Path) -> tuple[RunConfig, int]:
    """The config and seed count in a run directory's config.json; a key added since it was
    written reads as `ADDED_FIELDS` says, any other absent key as its default, and a key of
    `REMOVED_FIELDS` is dropped."""
    path = run_dir / CONFIG_FILE
    try:
        stored = json.loads(path.read_text())
    except FileNotFoundError:
        raise RunError(
            f"{run_dir} holds no {CONFIG_FILE}: no run to resume (give --task and --method to start one)"
        ) from None
    except (OSError, json.JSONDecodeError) as error:
        raise RunError(f"{path} is unreadable: {error}") from error
    if not isinstance(stored, dict) or not isinstance(stored.get("seeds"), int):
        raise RunError(f"{path} does not hold a run's config (no seed count)")
    stored, _ = split_provenance(stored)
    seeds = stored.pop("seeds")
    try:
        for dotted, value in ADDED_FIELDS.items():
            *parents, name = dotted.split(".")
            functools.reduce(lambda group, key: group.setdefault(key, {}), parents, stored).setdefault(name, value)
        for dotted in REMOVED_FIELDS:
            *parents, name = dotted.split(".")
            functools.reduce(lambda group, key: group.get(key, {}), parents, stored).pop(name, None)
        return overrides.from_json(RunConfig, stored, "config"), seeds
    except (TypeError, AttributeError, ValueError) as error:
        raise RunError(f"{path} does not hold a run config this version can read: {error}") from error


def run_from_args(args: argparse.Namespace) -> tuple[RunConfig, int]:
    """(config, seeds): from the profile, or, resuming without --task and --method, from the run's
    config.json; the flags and --set given apply on top (and a resume refuses what it cannot change)."""
    if args.task is not None:
        return config_from_args(args), 1 if args.seeds is None else args.seeds
    check_directory(Path(args.out))
    config, seeds = stored_run(Path(args.out))
    return overrides.with_values(config, _settings(config, args)), seeds if args.seeds is None else args.seeds


def resume_command(args: argparse.Namespace) -> str:
    """The command that goes on with the run of `args`: its config.json holds the rest."""
    goal_images = [] if args.goal_images is None else ["--goal-images", args.goal_images]
    return shlex.join(["python", "-m", "experiments.train", "--out", args.out, "--resume", *goal_images])


def main(argv=None) -> int:
    show_messages()
    args = parse_args(argv)
    sharding.initialize_distributed()
    try:
        config, seeds = run_from_args(args)
        with stop_signals() as stop:
            summary = train(
                config,
                seeds,
                Path(args.out),
                args.resume,
                args.goal_images,
                not args.no_progress,
                args.videos,
                stop,
                args.vae_cache,
            )
    except Interrupted as interrupt:
        print(f"{interrupt}; resume with: {resume_command(args)}", file=sys.stderr)
        return 128 + interrupt.signum
    except (RunError, ValueError, goal_data.GoalImageError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except OSError as error:
        print(f"error: {failed_file(error)}", file=sys.stderr)
        return 1
    print(json.dumps({k: summary[k] for k in ("task", "method", "seeds", "env_steps")}))
    print(
        f"final evaluation measure (mean over starts, per seed): "
        f"{np.round(np.mean(summary['eval_measure'], axis=1), 4).tolist()}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
