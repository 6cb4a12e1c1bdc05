"""Run-directory checkpoints: bitwise round trip, keep-N, config mismatch, damaged and partial
checkpoints, checkpoints from before orbax's CheckpointManager, and fields renamed since a checkpoint
was written."""

import dataclasses
import enum
import json
import shutil
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from r3l_jax import checkpoint as ckpt
from r3l_jax import counters
from r3l_jax import train_state as ts
from r3l_jax.config import Config


@struct.dataclass
class Inner:
    weights: jax.Array
    counts: jax.Array
    absent: jax.Array | None


@struct.dataclass
class State:
    inner: Inner
    image: jax.Array
    bits: jax.Array
    key: jax.Array
    empty: tuple
    maybe: Inner | None


def make_state(seed: int = 0) -> State:
    rng = np.random.default_rng(seed)
    weights = rng.standard_normal((3, 4)).astype(np.float32)
    weights[0, 0] = np.nan  # payload bits must survive too
    return State(
        inner=Inner(jnp.asarray(weights), jnp.arange(5, dtype=jnp.int32) - 2, None),
        image=jnp.asarray(rng.integers(0, 256, (2, 4, 4, 3), dtype=np.uint8)),
        bits=jnp.asarray([0, 1, 2**32 - 1], dtype=jnp.uint32),
        key=jax.random.split(jax.random.key(seed), 2),
        empty=(),
        maybe=None,
    )


CONFIG = {"sac": {"batch_size": 256, "hidden": [512, 512]}, "seed": 0}


def bitwise_equal(a, b) -> bool:
    def leaf_equal(x, y):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        x, y = np.asarray(x), np.asarray(y)
        return x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()

    return jax.tree.structure(a) == jax.tree.structure(b) and all(jax.tree.leaves(jax.tree.map(leaf_equal, a, b)))


def test_round_trip_is_bitwise(tmp_path):
    state = make_state(1)
    path = ckpt.save(tmp_path, 10, state, CONFIG)
    assert path == tmp_path.absolute() / "checkpoints" / "10"
    assert ckpt.latest_step(tmp_path) == 10
    restored, step = ckpt.restore(tmp_path, make_state(2), CONFIG)
    assert step == 10
    assert bitwise_equal(state, restored)
    assert restored.key.dtype == state.key.dtype
    assert jnp.array_equal(
        jax.random.key_data(jax.random.split(restored.key[0])), jax.random.key_data(jax.random.split(state.key[0]))
    )
    assert ckpt.load_config(tmp_path) == CONFIG


def test_restore_into_abstract_like(tmp_path):
    state = make_state(3)
    ckpt.save(tmp_path, 0, state, CONFIG)
    restored, _ = ckpt.restore(tmp_path, jax.eval_shape(make_state), CONFIG)
    assert bitwise_equal(state, restored)


def test_keeps_newest_n_and_explicit_step(tmp_path):
    for step in (1, 2, 3, 4):
        ckpt.save(tmp_path, step, make_state(step), CONFIG, keep=2)
    assert ckpt.complete_steps(tmp_path) == [3, 4]
    restored, step = ckpt.restore(tmp_path, make_state(), CONFIG, step=3)
    assert step == 3 and bitwise_equal(restored, make_state(3))
    ckpt.save(tmp_path, 4, make_state(7), CONFIG, keep=2)  # re-saving a step replaces it
    assert ckpt.complete_steps(tmp_path) == [3, 4]
    assert bitwise_equal(ckpt.restore(tmp_path, make_state(), CONFIG)[0], make_state(7))
    with pytest.raises(FileNotFoundError):
        ckpt.restore(tmp_path, make_state(), CONFIG, step=1)


def test_config_mismatch_names_every_key(tmp_path):
    ckpt.save(tmp_path, 5, make_state(), CONFIG)
    other = {"sac": {"batch_size": 8, "hidden": [512, 512]}, "seed": 0, "new": "x"}
    with pytest.raises(ckpt.CheckpointMismatch) as info:
        ckpt.restore(tmp_path, make_state(), other)
    message = str(info.value)
    assert "sac.batch_size: checkpoint 256, this run 8" in message
    assert 'new: checkpoint <absent>, this run "x"' in message
    assert "hidden" not in message and "seed" not in message


def test_a_removed_setting_in_a_checkpoint_is_dropped_whatever_it_held(tmp_path):
    """A key this version removed (an unread setting) may stand in a stored config; an added one may be absent."""
    ckpt.save(tmp_path, 5, make_state(), CONFIG)
    current = {"sac": {"hidden": [512, 512]}, "seed": 0, "new": "x"}
    with pytest.raises(ckpt.CheckpointMismatch, match="sac.batch_size: checkpoint 256, this run <absent>"):
        ckpt.restore(tmp_path, make_state(), current, added={"new": "x"})
    restored, _ = ckpt.restore(tmp_path, make_state(), current, added={"new": "x"}, removed=("sac.batch_size",))
    assert bitwise_equal(restored, make_state())
    assert ckpt.config_differences(CONFIG, current, removed=("sac.batch_size",)) == [
        'new: checkpoint <absent>, this run "x"'
    ]


def test_shape_mismatch_is_checkpoint_error(tmp_path):
    ckpt.save(tmp_path, 5, make_state(), CONFIG)
    wrong = make_state().replace(bits=jnp.zeros(4, jnp.uint32))
    with pytest.raises(ckpt.CheckpointError, match=r"\.bits: checkpoint uint32\(3,\), this run uint32\(4,\)"):
        ckpt.restore(tmp_path, wrong, CONFIG)
    with pytest.raises(ckpt.CheckpointError, match="tree differs"):
        ckpt.restore(tmp_path, {"x": jnp.zeros(3)}, CONFIG)


@struct.dataclass
class TrainStateBeforeTheRename:
    """`train_state.TrainState` as the checkpoints of runs made before its second policy's field
    was `second` hold it: the same fields in the same order, the second one named `perturb`."""

    forward: dict
    perturb: dict | None
    vae: None
    env_steps: counters.UInt64
    grad_steps: counters.UInt64
    key: jax.Array


def test_a_checkpoint_whose_second_policy_is_named_perturb_restores_into_second(tmp_path):
    def policy(seed: int) -> dict:
        # A dict key of the old name is data, not the field: it stays as it is.
        return {"sac": jnp.arange(3.0) + seed, "perturb": jnp.full(2, seed, jnp.int32)}

    five = counters.add(counters.zero(), 5)
    old = TrainStateBeforeTheRename(policy(1), policy(2), None, five, counters.zero(), jax.random.key(4))
    ckpt.save(tmp_path, 3, old, CONFIG)
    stored = json.loads((tmp_path / "checkpoints" / "3" / "manifest" / "manifest.json").read_text())["leaves"]
    assert [leaf["path"] for leaf in stored if "perturb" in leaf["path"]] == [
        ".forward['perturb']",
        ".perturb['perturb']",
        ".perturb['sac']",
    ]
    like = ts.TrainState(policy(0), policy(0), None, counters.zero(), counters.zero(), jax.random.key(0))
    restored, _ = ckpt.restore(tmp_path, like, CONFIG)
    assert bitwise_equal(restored.second, old.perturb) and bitwise_equal(restored.forward, old.forward)
    assert counters.to_int(restored.env_steps) == 5 and bitwise_equal(restored.key, old.key)
    # Only the renamed field is read under its new name: any other tree is still refused.
    with pytest.raises(ckpt.CheckpointError, match="tree differs"):
        ckpt.restore(tmp_path, {"forward": policy(0), "second": policy(0)}, CONFIG)


# Orbax's failed async reads sometimes leave an "Event loop is closed" callback behind; it is noise, not a fault.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_damaged_checkpoints_raise_checkpoint_error(tmp_path):
    ckpt.save(tmp_path, 5, make_state(), CONFIG)
    step_dir = tmp_path.absolute() / "checkpoints" / "5"
    data_files = [p for p in (step_dir / "state").rglob("*") if p.is_file() and p.parent.name == "d"]
    assert data_files
    for p in data_files:  # every chunk truncated to half
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(ckpt.CheckpointError, match=str(step_dir)):
        ckpt.restore(tmp_path, make_state(), CONFIG)

    ckpt.save(tmp_path, 6, make_state(), CONFIG)
    (tmp_path / "checkpoints" / "6" / "state" / "manifest.ocdbt").unlink()
    with pytest.raises(ckpt.CheckpointError, match="checkpoints/6"):
        ckpt.restore(tmp_path, make_state(), CONFIG, step=6)

    ckpt.save(tmp_path, 7, make_state(), CONFIG, keep=5)
    (tmp_path / "checkpoints" / "7" / "config" / "config.json").unlink()
    assert ckpt.latest_step(tmp_path) == 6  # a checkpoint without its config is not complete
    with pytest.raises(ckpt.CheckpointError, match="missing config.json"):
        ckpt.restore(tmp_path, make_state(), CONFIG, step=7)

    ckpt.save(tmp_path, 8, make_state(), CONFIG, keep=5)
    manifest = tmp_path / "checkpoints" / "8" / "manifest" / "manifest.json"
    manifest.write_text('{"format_version": 1, "leaves": [{"path"')
    with pytest.raises(ckpt.CheckpointError, match="cannot read manifest.json"):
        ckpt.restore(tmp_path, make_state(), CONFIG, step=8)
    manifest.write_text('{"format_version": 1, "leaves": [{}]}')
    with pytest.raises(ckpt.CheckpointError, match="malformed manifest.json"):
        ckpt.restore(tmp_path, make_state(), CONFIG, step=8)


def test_partial_directories_are_ignored_and_cleaned(tmp_path):
    ckpt.save(tmp_path, 5, make_state(5), CONFIG)
    root = tmp_path / "checkpoints"
    # A crash while orbax wrote step 9, two while a save from before the manager wrote steps 9 and 8
    # (in its own partial directories), and a half-copied step directory without config or manifest.
    (root / "9.orbax-checkpoint-tmp" / "state.orbax-checkpoint-tmp").mkdir(parents=True)
    (root / ".partial-9-abcd" / "state.orbax-checkpoint-tmp-1234").mkdir(parents=True)
    (root / ".partial-8-ef01" / "state").mkdir(parents=True)
    (root / ".partial-8-ef01" / "config.json").write_text(json.dumps(CONFIG))
    (root / "10" / "state").mkdir(parents=True)
    assert ckpt.latest_step(tmp_path) == 5
    restored, step = ckpt.restore(tmp_path, make_state(), CONFIG)
    assert step == 5 and bitwise_equal(restored, make_state(5))
    ckpt.save(tmp_path, 9, make_state(9), CONFIG)
    assert not list(root.glob(".partial-*")) and not list(root.glob("*.orbax-checkpoint-tmp*"))
    assert ckpt.latest_step(tmp_path) == 9
    assert bitwise_equal(ckpt.restore(tmp_path, make_state(), CONFIG)[0], make_state(9))


def test_empty_state_and_no_checkpoint(tmp_path):
    assert ckpt.latest_step(tmp_path) is None
    with pytest.raises(FileNotFoundError):
        ckpt.restore(tmp_path, {}, CONFIG)
    ckpt.save(tmp_path, 0, {"a": None, "b": ()}, CONFIG)
    assert ckpt.restore(tmp_path, {"a": None, "b": ()}, CONFIG) == ({"a": None, "b": ()}, 0)


class Mode(enum.Enum):
    FAST = "fast"


@dataclasses.dataclass(frozen=True)
class Small:
    mode: Mode = Mode.FAST
    kind: Literal["a", "b"] = "a"
    pairs: tuple[tuple[str, int], ...] = (("x", 1),)


def test_config_to_dict_is_json_and_round_trips_through_a_checkpoint(tmp_path):
    assert ckpt.config_to_dict(Small()) == {"mode": "fast", "kind": "a", "pairs": [["x", 1]]}
    config = ckpt.config_to_dict(Config())
    assert config["sac"]["batch_size"] == 256 and config["obs"]["image_shape"] == [32, 32, 3]
    json.dumps(config)
    ckpt.save(tmp_path, 1, {"x": jnp.zeros(2)}, config)
    ckpt.restore(tmp_path, {"x": jnp.zeros(2)}, config)
    changed = ckpt.config_to_dict(dataclasses.replace(Config(), sac=dataclasses.replace(Config().sac, batch_size=8)))
    with pytest.raises(ckpt.CheckpointMismatch, match="sac.batch_size: checkpoint 256, this run 8"):
        ckpt.restore(tmp_path, {"x": jnp.zeros(2)}, changed)
    with pytest.raises(TypeError, match=r"config\.f"):
        ckpt.config_to_dict({"f": object()})


def test_failed_save_leaves_previous_checkpoint_latest(tmp_path, monkeypatch):
    ckpt.save(tmp_path, 1, make_state(1), CONFIG)

    def fail_after_state(path, obj):
        raise OSError("disk full")

    monkeypatch.setattr(ckpt, "_write_json", fail_after_state)
    with pytest.raises(OSError, match="disk full"):
        ckpt.save(tmp_path, 2, make_state(2), CONFIG)
    assert ckpt.latest_step(tmp_path) == 1
    assert [p.name for p in (tmp_path / "checkpoints").iterdir()] == ["1"]  # nothing of step 2 is left
    assert bitwise_equal(ckpt.restore(tmp_path, make_state(), CONFIG)[0], make_state(1))


# Written by `checkpoint.save` before it used orbax's CheckpointManager: `make_state(1)` at step 10
# with CONFIG, its `config.json` and `manifest.json` beside `state/`.
EARLIER_LAYOUT_RUN = Path(__file__).parent / "data" / "earlier_layout_run"


def test_a_checkpoint_from_before_the_manager_restores_and_counts_among_the_kept(tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(EARLIER_LAYOUT_RUN, run_dir)
    assert ckpt.latest_step(run_dir) == 10 and ckpt.load_config(run_dir) == CONFIG
    restored, step = ckpt.restore(run_dir, make_state(2), CONFIG)
    assert step == 10 and bitwise_equal(restored, make_state(1))
    with pytest.raises(ckpt.CheckpointMismatch, match="seed: checkpoint 0, this run 1"):
        ckpt.restore(run_dir, make_state(), CONFIG | {"seed": 1})

    ckpt.save(run_dir, 20, make_state(3), CONFIG, keep=2)  # a resumed run's next checkpoint
    assert ckpt.complete_steps(run_dir) == [10, 20]
    assert bitwise_equal(ckpt.restore(run_dir, make_state(), CONFIG, step=10)[0], make_state(1))
    ckpt.save(run_dir, 30, make_state(4), CONFIG, keep=2)
    assert ckpt.complete_steps(run_dir) == [20, 30] and not (run_dir / "checkpoints" / "10").exists()
    assert bitwise_equal(ckpt.restore(run_dir, make_state(), CONFIG)[0], make_state(4))
