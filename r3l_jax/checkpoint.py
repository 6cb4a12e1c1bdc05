"""Checkpoints of a training run: any pytree train state plus the run's config, under `run_dir/checkpoints/`.

`run_dir/checkpoints/` is the directory of an orbax `CheckpointManager`, and a checkpoint is its step
`<step>/`, with three items: `state/` (the state's leaves, `StandardSave`), `config/config.json` (the
run's config) and `manifest/manifest.json` (every leaf's tree path, shape and dtype), the last two
`JsonSave`. Orbax writes a step whole as `<step>.orbax-checkpoint-tmp/` and renames it to `<step>/`;
the rename is the commit, so a process killed at any point leaves either the complete new checkpoint
or none, and `latest_step` never sees a partial one. The manager keeps the `keep` highest steps.

Checkpoints written before the manager hold the same `state/` with `config.json` and `manifest.json`
beside it; they are read as they are, and count among the steps that `keep` keeps.

The state is stored as a flat dict of its leaves, and typed PRNG keys as their raw `key_data`, so
nothing depends on how a given orbax version treats custom pytree nodes, `None` or key dtypes; the
structure comes back from `like` at restore, checked against the manifest. One writer per run
directory is assumed.

Sharded states (`r3l_jax.sharding`) are saved shard by shard and restored onto the shardings of
`like`. In a multi-process run every process calls `save` and `restore`: orbax writes and reads each
process's shards on a filesystem all of them see, and its primary host, process 0, alone makes,
renames and deletes the directories.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import json
import logging
import os
import re
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from r3l_jax import sharding

CHECKPOINTS = "checkpoints"
STATE = "state"
CONFIG = "config"
MANIFEST = "manifest"
CONFIG_FILE = "config.json"
MANIFEST_FILE = "manifest.json"
JSON_ITEMS = {CONFIG: CONFIG_FILE, MANIFEST: MANIFEST_FILE}
# A save from before the manager wrote its checkpoint into `.partial-<step>-*` and renamed it; one
# killed before the rename left that directory behind.
EARLIER_PARTIAL_PREFIX = ".partial-"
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


def _item_file(step_dir: Path, item: str) -> Path:
    """The file of one JSON item of a checkpoint: in the item's directory, or beside `state/` in a
    checkpoint from before the manager. Both layouts are read as files, by one code path."""
    item_dir = step_dir / item
    return (item_dir if item_dir.is_dir() else step_dir) / JSON_ITEMS[item]


def _missing_files(step_dir: Path) -> list[str]:
    """The JSON items a step directory lacks, by file name. Orbax's rename commits a step, so only a
    step directory that no save made whole (a half copy, say) lacks any."""
    paths = [_item_file(step_dir, item) for item in JSON_ITEMS]
    return [path.name for path in paths if not path.is_file()]


def complete_steps(run_dir) -> list[int]:
    """Steps of the complete checkpoints in `run_dir`, ascending."""
    root = _checkpoints_dir(run_dir)
    if not root.is_dir():
        return []
    return sorted(int(p.name) for p in root.iterdir() if p.name.isdigit() and not _missing_files(p))


def latest_step(run_dir) -> int | None:
    """The newest complete checkpoint's step, or None when there is none."""
    steps = complete_steps(run_dir)
    return steps[-1] if steps else None


def _write_json(path: Path, obj) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())


class _JsonItem(ocp.CheckpointHandler):
    """A `JsonSave` item written whole, by process 0, before the state's writes begin: orbax saves a
    step's items in name order, and blocking handlers as it comes to them. Orbax's own JSON handler
    writes beside the state instead, so a failed config or manifest would leave the state's writes
    going on after `save` has raised and cleared the step."""

    def __init__(self, filename: str):
        self.filename = filename

    def save(self, directory, args: ocp.args.JsonSave) -> None:
        if sharding.is_writer():
            _write_json(Path(directory) / self.filename, args.item)

    def restore(self, directory, args=None):
        raise NotImplementedError("a checkpoint's JSON items are read as files, by `_read_item`")


def _handlers() -> ocp.handlers.DefaultCheckpointHandlerRegistry:
    """The items of a step: the leaves, and the config and manifest as JSON files named for what they
    hold (both sort before `state`, so they are written first)."""
    registry = ocp.handlers.DefaultCheckpointHandlerRegistry()
    leaves = ocp.StandardCheckpointHandler()
    registry.add(STATE, ocp.args.StandardSave, leaves)
    registry.add(STATE, ocp.args.StandardRestore, leaves)
    for item, filename in JSON_ITEMS.items():
        registry.add(item, ocp.args.JsonSave, _JsonItem(filename))
    return registry


def _manager(root: Path, keep: int | None = None) -> ocp.CheckpointManager:
    """Orbax's manager of the checkpoints in `root`, keeping the `keep` highest steps (all for None)."""
    options = ocp.CheckpointManagerOptions(
        preservation_policy=None if keep is None else ocp.checkpoint_managers.LatestN(keep),
        enable_async_checkpointing=False,  # `save` returns once its checkpoint is committed
        lightweight_initialize=True,  # the steps' own orbax metadata is never used
    )
    return ocp.CheckpointManager(root, options=options, handler_registry=_handlers())


def _is_key(x) -> bool:
    return jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _leaf_entry(path: str, leaf) -> dict:
    # A key's dtype string names its impl (key<fry>, key<rbg>), so it alone tells keys apart at restore.
    return {"path": path, "shape": list(np.shape(leaf)), "dtype": str(leaf.dtype)}


def _as_array(leaf):
    return leaf if hasattr(leaf, "dtype") and hasattr(leaf, "shape") else jax.numpy.asarray(leaf)


def _leaf_name(i: int) -> str:
    return f"leaf_{i:06d}"


def _paths_and_leaves(state) -> list[tuple[str, Any]]:
    flat, _ = jax.tree_util.tree_flatten_with_path(state)
    return [(jax.tree_util.keystr(p), _as_array(x)) for p, x in flat]


def _manifest(step: int, paths_and_leaves: list[tuple[str, Any]]) -> dict:
    return {
        "format_version": FORMAT_VERSION,
        "step": step,
        "leaves": [
            _leaf_entry(path, leaf) | ({"key_impl": str(jax.random.key_impl(leaf))} if _is_key(leaf) else {})
            for path, leaf in paths_and_leaves
        ],
    }


def _stored_arrays(paths_and_leaves: list[tuple[str, Any]]) -> dict:
    return {
        _leaf_name(i): jax.random.key_data(leaf) if _is_key(leaf) else leaf
        for i, (_, leaf) in enumerate(paths_and_leaves)
    }


def _remove_unfinished(root: Path) -> None:
    """Delete what killed or failed saves left in `root`: orbax's temporary steps (a save of the same
    step would find its name taken) and the partial directories of saves from before the manager."""
    if not root.is_dir():
        return
    leftovers = [Path(p.get()) for p in ocp.path.step.all_temporary_paths(root)]
    for path in [*leftovers, *root.glob(EARLIER_PARTIAL_PREFIX + "*")]:
        shutil.rmtree(path, ignore_errors=True)


@contextlib.contextmanager
def _orbax_tracebacks_unlogged():
    """Orbax's threads log a failed write with its traceback before the save raises it; `save`
    raises it as one CheckpointWriteError with the traceback chained, so a full disk reads as one line."""
    orbax_logger = logging.getLogger("absl")

    def without_traceback(record: logging.LogRecord) -> bool:
        return record.exc_info is None

    orbax_logger.addFilter(without_traceback)
    try:
        yield
    finally:
        orbax_logger.removeFilter(without_traceback)


def save(run_dir, step: int, state, config: dict, keep: int = 2) -> Path:
    """Write `state` and `config` as `run_dir/checkpoints/<step>/`; keep only the newest `keep` checkpoints.

    The steps beyond the `keep` highest are deleted once the new one is committed. Saving a step that
    exists replaces it: the old one is deleted first, as orbax never writes over a step. What killed
    saves left behind is removed first. Returns the checkpoint's directory.
    """
    if keep < 1:
        raise ValueError(f"keep must be >= 1, got {keep}")
    step = int(step)
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    config_json = json.loads(json.dumps(config))  # fails early on a config that JSON cannot hold
    paths_and_leaves = _paths_and_leaves(state)
    items = {CONFIG: ocp.args.JsonSave(config_json), MANIFEST: ocp.args.JsonSave(_manifest(step, paths_and_leaves))}
    if paths_and_leaves:  # orbax refuses an empty tree; a state without leaves is all in the manifest
        items[STATE] = ocp.args.StandardSave(_stored_arrays(paths_and_leaves))

    root = _checkpoints_dir(run_dir)
    final = root / str(step)
    writer = sharding.is_writer()
    try:
        if writer:
            _remove_unfinished(root)
        with _orbax_tracebacks_unlogged(), _manager(root, keep) as manager:
            if step in manager.all_steps():
                manager.delete(step)
            manager.save(step, args=ocp.args.Composite(**items), force=True)
    except BaseException as error:
        if writer:
            _remove_unfinished(root)
        if isinstance(error, Exception):  # orbax and tensorstore raise many types for a failed write
            raise CheckpointWriteError(getattr(error, "errno", None), _reason(error), str(final)) from error
        raise
    return final


def _reason(error: Exception) -> str:
    """An error in one line: an OSError's strerror, else its type and first line (tensorstore's
    messages carry its whole JSON spec; the first 300 characters name the fault)."""
    if isinstance(error, OSError) and error.strerror:
        return error.strerror
    first_line = str(error).splitlines()[0][:300] if str(error) else ""
    return f"{type(error).__name__}: {first_line}"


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


def _read_item(step_dir: Path, item: str):
    path = _item_file(step_dir, item)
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
    return _read_item(step_dir, CONFIG)


# Attributes of the state renamed since checkpoints were first written, old name -> new: a stored
# leaf path is read under today's names, so the run directories made before a rename still resume.
# The train state's second policy was `perturb` whatever its role.
RENAMED_ATTRIBUTES = {"perturb": "second"}


def _current_path(path: str) -> str:
    """A stored leaf path (`jax.tree_util.keystr`: `.attribute`, `['key']`, `[index]`) with its
    renamed attributes under today's names; what brackets hold is data and stays as it is."""

    def rename(match: re.Match) -> str:
        attribute = match[1]
        return match[0] if attribute is None else "." + RENAMED_ATTRIBUTES.get(attribute, attribute)

    return re.sub(r"\[[^\]]*\]|\.(\w+)", rename, path)


def _manifest_differences(stored: list[dict], expected: list[dict]) -> list[str]:
    """How the leaves a checkpoint's manifest lists (read under today's names) differ from those of
    the state restored into: the tree paths that only one has, else each leaf of another shape or
    dtype. Empty when they fit."""
    stored = [{**e, "path": _current_path(e["path"])} for e in stored]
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


def _read_arrays(step_dir: Path, step: int, targets: dict) -> dict:
    """The stored leaves of checkpoint `step`, read by orbax into `targets`."""
    try:
        with _manager(step_dir.parent) as manager:
            restored = manager.restore(step, args=ocp.args.Composite(**{STATE: ocp.args.StandardRestore(targets)}))
    except Exception as e:  # orbax and tensorstore raise many types for missing or damaged files
        raise CheckpointError(f"checkpoint {step_dir}: cannot read {STATE}/: {_reason(e)}") from e
    arrays = restored[STATE]
    bad = [n for n, t in targets.items() if not _fits(arrays.get(n), t)]
    if bad:
        raise CheckpointError(f"checkpoint {step_dir}: {STATE}/ holds wrong arrays for {bad[:5]}")
    return arrays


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
    missing = _missing_files(step_dir)
    if missing:
        raise CheckpointError(f"checkpoint {step_dir} is incomplete: missing {', '.join(missing)}")
    differences = config_differences(_read_item(step_dir, CONFIG), config, ignore, added, removed)
    if differences:
        raise CheckpointMismatch(f"checkpoint {step_dir} was written with another config: " + "; ".join(differences))

    manifest = _read_item(step_dir, MANIFEST)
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
        errors = _manifest_differences(stored, expected)
        if not errors:
            targets = {_leaf_name(i): _target(entry, x) for i, (entry, x) in enumerate(zip(stored, like_leaves))}
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"checkpoint {step_dir}: malformed {MANIFEST_FILE}: {e!r}") from e
    if errors:
        raise CheckpointError(f"checkpoint {step_dir} does not fit this state: " + "; ".join(errors))
    arrays = _read_arrays(step_dir, step, targets) if targets else {}

    leaves = [
        jax.random.wrap_key_data(arrays[_leaf_name(i)], impl=entry["key_impl"])
        if "key_impl" in entry
        else arrays[_leaf_name(i)]
        for i, entry in enumerate(stored)
    ]
    return jax.tree_util.tree_unflatten(treedef, leaves), step
