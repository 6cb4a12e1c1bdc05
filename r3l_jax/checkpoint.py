"""Checkpoints of a training run: any pytree train state plus the run's config, under `run_dir/checkpoints/`.

Layout: `run_dir/checkpoints/<step>/` holds `state/` (orbax), `config.json` and `manifest.json` (every
leaf's tree path, shape and dtype). A checkpoint is written whole into a hidden `.partial-<step>-*`
directory and then renamed to `<step>`; the rename is the commit, so a process killed at any point
leaves either the complete new checkpoint or none, and `latest_step` never sees a partial one.

The state is stored as a flat dict of its leaves, and typed PRNG keys as their raw `key_data`, so
nothing depends on how a given orbax version treats custom pytree nodes, `None` or key dtypes; the
structure comes back from `like` at restore. One writer per run directory is assumed.

Sharded states (`r3l_jax.sharding`) are saved shard by shard and restored onto the shardings of
`like`. In a multi-process run every process calls `save` and `restore` (orbax writes and reads
each process's shards on a filesystem all of them see); process 0 alone makes, renames and
deletes the directories, and the others wait for it at barriers.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import os
import shutil
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils

from r3l_jax import sharding

CHECKPOINTS = "checkpoints"
STATE = "state"
CONFIG_FILE = "config.json"
MANIFEST_FILE = "manifest.json"
PARTIAL_PREFIX = ".partial-"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be read: missing or truncated files, or a state of another shape."""


class CheckpointMismatch(ValueError):
    """The checkpoint was written by a run with another config."""


class CheckpointWriteError(OSError):
    """A checkpoint that could not be written (a full disk, say): its filename is the checkpoint's
    directory, its strerror the reason. Nothing of it is left, and the checkpoints before it are kept."""


def config_to_dict(config: Any) -> Any:
    """Nested (frozen) dataclasses, tuples, lists, dicts and enums as plain JSON-able values.

    Dataclasses become dicts of their fields, tuples become lists, enums their value; anything that
    `json` cannot write raises TypeError naming where it sits.
    """
    return _to_json_value(config, "config")


def _to_json_value(value: Any, where: str) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_json_value(getattr(value, f.name), f"{where}.{f.name}") for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return _to_json_value(value.value, where)
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (tuple, list)):
        return [_to_json_value(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, dict):
        if not all(isinstance(k, str) for k in value):
            raise TypeError(f"{where}: dict keys must be str for JSON, got {list(value)}")
        return {k: _to_json_value(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"{where}: {type(value).__name__} is not JSON-able")


def _checkpoints_dir(run_dir) -> Path:
    return Path(run_dir).absolute() / CHECKPOINTS


def _is_complete(step_dir: Path) -> bool:
    # manifest.json is written last inside the partial directory, but the rename is what commits;
    # the file checks only reject directories that were not made by `save` (e.g. a half copy).
    return (step_dir / MANIFEST_FILE).is_file() and (step_dir / CONFIG_FILE).is_file()


def complete_steps(run_dir) -> list[int]:
    """Steps of the complete checkpoints in `run_dir`, ascending."""
    root = _checkpoints_dir(run_dir)
    if not root.is_dir():
        return []
    return sorted(int(p.name) for p in root.iterdir() if p.name.isdigit() and _is_complete(p))


def latest_step(run_dir) -> int | None:
    """The newest complete checkpoint's step, or None when there is none."""
    steps = complete_steps(run_dir)
    return steps[-1] if steps else None


def _is_key(x) -> bool:
    return jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _leaf_entry(path: str, leaf) -> dict:
    # A key's dtype string names its impl (key<fry>, key<rbg>), so it alone tells keys apart at restore.
    return {"path": path, "shape": list(np.shape(leaf)), "dtype": str(leaf.dtype)}


def _as_array(leaf):
    return leaf if hasattr(leaf, "dtype") and hasattr(leaf, "shape") else jax.numpy.asarray(leaf)


def _write_json(path: Path, obj) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save(run_dir, step: int, state, config: dict, keep: int = 2) -> Path:
    """Write `state` and `config` as `run_dir/checkpoints/<step>/`; keep only the newest `keep` checkpoints.

    The new checkpoint is always kept, with the `keep - 1` highest other steps; older ones are deleted
    only once the new one is committed. Saving a step that exists replaces it. Leftover partial
    directories of an earlier crash are removed first. Returns the checkpoint's directory.
    """
    if keep < 1:
        raise ValueError(f"keep must be >= 1, got {keep}")
    step = int(step)
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    config_json = json.loads(json.dumps(config))  # fails early on a config that JSON cannot hold
    root = _checkpoints_dir(run_dir)
    writer = sharding.is_writer()
    if writer:
        root.mkdir(parents=True, exist_ok=True)
        for stale in root.glob(PARTIAL_PREFIX + "*"):
            shutil.rmtree(stale, ignore_errors=True)

    flat, _ = jax.tree_util.tree_flatten_with_path(state)
    paths_and_leaves = [(jax.tree_util.keystr(p), _as_array(x)) for p, x in flat]
    manifest = {
        "format_version": FORMAT_VERSION,
        "step": step,
        "leaves": [
            _leaf_entry(path, leaf) | ({"key_impl": str(jax.random.key_impl(leaf))} if _is_key(leaf) else {})
            for path, leaf in paths_and_leaves
        ],
    }
    arrays = {
        _leaf_name(i): jax.random.key_data(leaf) if _is_key(leaf) else leaf
        for i, (_, leaf) in enumerate(paths_and_leaves)
    }

    partial = root / f"{PARTIAL_PREFIX}{step}-{_shared_token()}"
    final = root / str(step)
    try:
        if writer:
            partial.mkdir()
        sharding.barrier(f"checkpoint {step}: partial directory made")
        if arrays:  # orbax refuses an empty tree; a state without leaves is all in the manifest
            with ocp.StandardCheckpointer() as checkpointer:
                checkpointer.save(partial / STATE, arrays)
                checkpointer.wait_until_finished()
        if writer:
            _write_json(partial / CONFIG_FILE, config_json)
            _write_json(partial / MANIFEST_FILE, manifest)
    except BaseException as error:
        if writer:
            shutil.rmtree(partial, ignore_errors=True)
        if isinstance(error, Exception):  # orbax and tensorstore raise many types for a failed write
            raise CheckpointWriteError(getattr(error, "errno", None), _reason(error), str(final)) from error
        raise

    if writer:
        _commit(root, partial, final, step, keep, run_dir)
    sharding.barrier(f"checkpoint {step}: committed")
    return final


def _shared_token() -> str:
    """A fresh name suffix, the same on every process (process 0's)."""
    return f"{int(multihost_utils.broadcast_one_to_all(np.uint32(uuid.uuid4().int % 2**32))):08x}"


def _commit(root: Path, partial: Path, final: Path, step: int, keep: int, run_dir) -> None:
    """Rename `partial` to `final` (the commit), then drop all but the newest `keep` checkpoints."""
    replaced = None
    if final.exists():
        replaced = root / f"{PARTIAL_PREFIX}{step}-replaced-{uuid.uuid4().hex[:8]}"
        os.rename(final, replaced)
    os.rename(partial, final)
    _fsync_dir(root)
    if replaced is not None:
        shutil.rmtree(replaced, ignore_errors=True)

    others = [s for s in complete_steps(run_dir) if s != step]
    for old in others[: max(0, len(others) - (keep - 1))]:
        shutil.rmtree(root / str(old), ignore_errors=True)


def _reason(error: Exception) -> str:
    """An error in one line: an OSError's strerror, else its type and first line (tensorstore's
    messages carry its whole JSON spec; the first 300 characters name the fault)."""
    if isinstance(error, OSError) and error.strerror:
        return error.strerror
    first_line = str(error).splitlines()[0][:300] if str(error) else ""
    return f"{type(error).__name__}: {first_line}"


def _leaf_name(i: int) -> str:
    return f"leaf_{i:06d}"


def _flatten_dict(d: dict, prefix: str = "") -> dict:
    flat = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            flat.update(_flatten_dict(v, key + "."))
        else:
            flat[key] = v
    return flat


_ABSENT = object()


def _show(value) -> str:
    return "<absent>" if value is _ABSENT else json.dumps(value)


def config_differences(
    stored: dict,
    current: dict,
    ignore: tuple[str, ...] = (),
    added: Mapping[str, Any] | None = None,
    removed: tuple[str, ...] = (),
) -> list[str]:
    """'dotted.key: checkpoint A, this run B' for every key whose value differs (nested dicts
    flattened), but the dotted keys in `ignore`. A dotted key of `added` that `stored` lacks reads
    as its value there: the value every run had before the key existed. A dotted key of `removed`
    is dropped from `stored`: a setting this version no longer has."""
    a = {k: v for k, v in {**(added or {}), **_flatten_dict(stored)}.items() if k not in removed}
    b = _flatten_dict(json.loads(json.dumps(current)))
    return [
        f"{k}: checkpoint {_show(a.get(k, _ABSENT))}, this run {_show(b.get(k, _ABSENT))}"
        for k in sorted((set(a) | set(b)) - set(ignore))
        if a.get(k, _ABSENT) != b.get(k, _ABSENT)
    ]


def _read_json(path: Path, step_dir: Path):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"checkpoint {step_dir}: cannot read {path.name}: {e}") from e


def _step_dir(run_dir, step: int | None) -> tuple[Path, int]:
    if step is None:
        step = latest_step(run_dir)
        if step is None:
            raise FileNotFoundError(f"no complete checkpoint in {_checkpoints_dir(run_dir)}")
    step_dir = _checkpoints_dir(run_dir) / str(int(step))
    if not step_dir.is_dir():
        raise FileNotFoundError(f"no checkpoint {step_dir}")
    return step_dir, int(step)


def load_config(run_dir, step: int | None = None) -> dict:
    """The config stored with a checkpoint (the newest when `step` is None)."""
    step_dir, _ = _step_dir(run_dir, step)
    return _read_json(step_dir / CONFIG_FILE, step_dir)


def _structure_errors(stored: list[dict], expected: list[dict]) -> list[str]:
    if [e["path"] for e in stored] != [e["path"] for e in expected]:
        only_stored = sorted({e["path"] for e in stored} - {e["path"] for e in expected})
        only_expected = sorted({e["path"] for e in expected} - {e["path"] for e in stored})
        return [
            f"tree differs ({len(stored)} leaves stored, {len(expected)} expected); "
            f"only in checkpoint: {only_stored[:5]}, only in this run: {only_expected[:5]}"
        ]
    return [
        f"{e['path']}: checkpoint {s['dtype']}{tuple(s['shape'])}, this run {e['dtype']}{tuple(e['shape'])}"
        for s, e in zip(stored, expected)
        if (s["shape"], s["dtype"]) != (e["shape"], e["dtype"])
    ]


def _target_sharding(like_leaf) -> jax.sharding.Sharding:
    """The `like` leaf's sharding when it has one; a key's only if named, since its data has one more
    axis than the key (a named sharding leaves trailing axes whole)."""
    sharding = getattr(like_leaf, "sharding", None)
    if sharding is None or (_is_key(like_leaf) and not isinstance(sharding, jax.sharding.NamedSharding)):
        return jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return sharding


def _target(entry: dict, like_leaf) -> jax.ShapeDtypeStruct:
    """What orbax should read for one leaf: key data for keys, placed as `_target_sharding` says."""
    sharding = _target_sharding(like_leaf)
    if "key_impl" in entry:
        data = jax.eval_shape(lambda: jax.random.key_data(jax.random.key(0, impl=entry["key_impl"])))
        return jax.ShapeDtypeStruct(tuple(entry["shape"]) + data.shape, data.dtype, sharding=sharding)
    return jax.ShapeDtypeStruct(tuple(entry["shape"]), np.dtype(entry["dtype"]), sharding=sharding)


def _fits(array, target: jax.ShapeDtypeStruct) -> bool:
    return array is not None and (array.shape, array.dtype) == (target.shape, target.dtype)


def restore(
    run_dir,
    like,
    config: dict,
    step: int | None = None,
    ignore: tuple[str, ...] = (),
    added: Mapping[str, Any] | None = None,
    removed: tuple[str, ...] = (),
):
    """Read a checkpoint (the newest when `step` is None) into the structure of `like`; returns (state, step).

    `like` is a state of the right structure, shapes and dtypes: a fresh one, or `jax.eval_shape` of
    its builder. Raises CheckpointMismatch when the stored config differs from `config`,
    CheckpointError when the checkpoint is unreadable or its tree, shapes or dtypes differ from `like`,
    and FileNotFoundError when there is no such checkpoint. Config keys in `ignore` may differ; the
    stored config may lack those of `added` and hold those of `removed` (see `config_differences`).
    """
    step_dir, step = _step_dir(run_dir, step)
    if not _is_complete(step_dir):
        missing = [n for n in (CONFIG_FILE, MANIFEST_FILE) if not (step_dir / n).is_file()]
        raise CheckpointError(f"checkpoint {step_dir} is incomplete: missing {', '.join(missing)}")
    differences = config_differences(_read_json(step_dir / CONFIG_FILE, step_dir), config, ignore, added, removed)
    if differences:
        raise CheckpointMismatch(f"checkpoint {step_dir} was written with another config: " + "; ".join(differences))

    manifest = _read_json(step_dir / MANIFEST_FILE, step_dir)
    try:
        stored = manifest["leaves"]
        expected_version = manifest["format_version"] == FORMAT_VERSION
    except (KeyError, TypeError) as e:
        raise CheckpointError(f"checkpoint {step_dir}: malformed {MANIFEST_FILE}") from e
    if not expected_version:
        raise CheckpointError(
            f"checkpoint {step_dir}: format version {manifest['format_version']}, this code reads {FORMAT_VERSION}"
        )

    flat, treedef = jax.tree_util.tree_flatten_with_path(like)
    like_leaves = [_as_array(x) for _, x in flat]
    expected = [_leaf_entry(jax.tree_util.keystr(p), x) for (p, _), x in zip(flat, like_leaves)]
    try:
        errors = _structure_errors(stored, expected)
        if not errors:
            targets = {_leaf_name(i): _target(entry, x) for i, (entry, x) in enumerate(zip(stored, like_leaves))}
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"checkpoint {step_dir}: malformed {MANIFEST_FILE}: {e!r}") from e
    if errors:
        raise CheckpointError(f"checkpoint {step_dir} does not fit this state: " + "; ".join(errors))
    arrays = {}
    if targets:
        try:
            with ocp.StandardCheckpointer() as checkpointer:
                arrays = checkpointer.restore(step_dir / STATE, targets)
        except Exception as e:  # orbax and tensorstore raise many types for missing or damaged files
            raise CheckpointError(f"checkpoint {step_dir}: cannot read {STATE}/: {_reason(e)}") from e
        bad = [n for n, t in targets.items() if not _fits(arrays.get(n), t)]
        if bad:
            raise CheckpointError(f"checkpoint {step_dir}: {STATE}/ holds wrong arrays for {bad[:5]}")

    leaves = [
        jax.random.wrap_key_data(arrays[_leaf_name(i)], impl=entry["key_impl"])
        if "key_impl" in entry
        else arrays[_leaf_name(i)]
        for i, entry in enumerate(stored)
    ]
    return jax.tree_util.tree_unflatten(treedef, leaves), step
