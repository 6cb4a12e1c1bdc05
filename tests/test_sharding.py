"""Seeds spread over devices (`r3l_jax.sharding`), on 4 host devices forced in subprocesses (the
device count is fixed when JAX starts): a run's `Placement` puts one block of seeds on each device
and gives them back whole; the compiled cycle and evaluation keep every state on the device owning
its seed and move nothing between devices; a checkpoint restores onto the shardings;
a sharded `experiments.train` run resumes bitwise, gives its seeds bitwise what a run with the same
seeds per device on fewer devices gives them, and matches the single-device run to float rounding.

Not bitwise against one device: on XLA:CPU a seed's float results already change in the last bits
with how many seeds one program batches (one device, no sharding: seed 0 trained with 0, 1 or 3
other seeds beside it), and a program compiled for several devices differs so from the same program
for one; with the same seeds per device, the number of devices changes nothing.
"""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from experiments import train
from experiments.profiles import make_run_config
from r3l_jax import checkpoint, sharding
from r3l_jax import iteration as it

ROOT = Path(__file__).resolve().parents[1]
DEVICES = 4
METHOD = "sac_state_true_resets"  # the cheapest program: state observations, one policy
COLLECTIVES = re.compile(r"\b(all-gather|all-reduce|all-to-all|collective-permute|reduce-scatter)\b")


def forced_devices_env(count: int) -> dict:
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={count}".strip()
    return dict(os.environ, XLA_FLAGS=flags)


@pytest.mark.parametrize(
    "seeds, local_devices, processes, expected",
    [(16, 8, 1, 8), (10, 8, 1, 5), (7, 8, 1, 7), (3, 2, 1, 1), (1, 4, 1, 1), (16, 8, 2, 8), (12, 8, 2, 6)],
)
def test_devices_per_process_is_the_most_that_divide_the_seeds(seeds, local_devices, processes, expected):
    assert sharding.devices_per_process(seeds, local_devices, processes) == expected


def test_seeds_that_do_not_split_over_the_processes_are_refused():
    with pytest.raises(ValueError, match="cannot be split evenly over 3 processes"):
        sharding.devices_per_process(10, 8, 3)


def check_placement() -> None:
    """Run in a subprocess with DEVICES devices (see the test below)."""
    seeds = 2 * DEVICES
    place = sharding.Placement(sharding.seed_mesh(seeds), seeds)
    keys = place.seed_keys(3)
    assert np.array_equal(raw(keys), raw(jax.random.split(jax.random.key(3), seeds)))
    one = {"w": np.arange(3, dtype=np.float32)}
    copies = place.per_seed(one)
    for placed in (keys, copies["w"]):
        blocks = sorted(placed.addressable_shards, key=lambda s: s.index[0].start)
        assert [s.device for s in blocks] == list(place.mesh.devices)
        assert [s.index[0] for s in blocks] == [slice(2 * i, 2 * i + 2) for i in range(DEVICES)]
    assert place.per_seed(None) is None
    host = place.to_host(copies)["w"]
    assert isinstance(host, np.ndarray) and np.array_equal(host, np.stack([one["w"]] * seeds))
    assert np.array_equal(place.first_seed(copies)["w"], one["w"])
    shared = place.everywhere(one)["w"].addressable_shards
    assert len(shared) == DEVICES and all(np.array_equal(s.data, one["w"]) for s in shared)
    assert place.restore_target(jax.eval_shape(lambda: copies))["w"].sharding == copies["w"].sharding


def test_placement_puts_one_block_of_seeds_on_each_device():
    command = [sys.executable, "-c", "from tests.test_sharding import check_placement; check_placement()"]
    done = subprocess.run(
        command, cwd=ROOT, env=forced_devices_env(DEVICES), capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-3000:]


def check_compiled_programs(run_dir: Path) -> None:
    """Run in a subprocess with DEVICES devices (see __main__)."""
    assert jax.device_count() == DEVICES
    config = make_run_config("smoke", "valve", METHOD).iteration
    mesh = sharding.seed_mesh(DEVICES)
    with pytest.raises(ValueError, match="3 seeds cannot be split evenly over the 4 devices"):
        it.make_iteration(config, 3, mesh=mesh)
    iteration = it.make_iteration(config, DEVICES, mesh=mesh)
    evaluate = it.make_evaluate(iteration, DEVICES)
    states = iteration.init(sharding.shard_seeds(jax.random.split(jax.random.key(0), DEVICES), mesh), None)
    goals = sharding.replicate(it.GoalExamples(None, None), mesh)
    key = jax.random.key(1)
    for program in (iteration.cycle.lower(states, goals), evaluate.lower(states, key)):
        found = COLLECTIVES.search(program.compile().as_text())
        assert found is None, f"the program moves data between devices: {found.group(0)}"

    def check_sharded(tree):
        for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]:
            where = jax.tree_util.keystr(path)
            assert x.sharding.is_equivalent_to(sharding.seed_sharding(mesh), x.ndim), (where, x.sharding)
            assert len(x.addressable_shards) == DEVICES and x.addressable_shards[0].data.shape[0] == 1, where

    for _ in range(2):  # the second cycle takes the first's donated outputs
        states, metrics = iteration.cycle(states, goals)
        check_sharded((states, metrics))
    check_sharded(evaluate(states, key))

    checkpoint.save(run_dir, 1, states, {})
    like = sharding.seed_sharded_shapes(jax.eval_shape(lambda: states), mesh)
    restored, _ = checkpoint.restore(run_dir, like, {})
    check_sharded(restored)
    for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(states), strict=True):
        assert np.array_equal(raw(a), raw(b))
    first = sharding.first_local_seed(states.train)
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(states.train), strict=True):
        assert np.array_equal(raw(a), raw(b)[0])


def test_programs_keep_each_seed_on_its_device_and_move_nothing(tmp_path):
    command = [sys.executable, "-m", "tests.test_sharding", str(tmp_path / "run")]
    done = subprocess.run(
        command, cwd=ROOT, env=forced_devices_env(DEVICES), capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-3000:]


def run_train(out: Path, seeds: int, devices: int, *extra: str) -> str:
    command = [sys.executable, "-m", "experiments.train", "--task", "valve", "--method", METHOD, "--seeds", str(seeds)]
    command += ["--profile", "smoke", "--no-progress", "--videos", "0", "--out", str(out), *extra]
    env = forced_devices_env(devices) if devices > 1 else os.environ
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stderr


def raw(x) -> np.ndarray:
    return np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x)


def checkpoint_arrays(run_dir: Path, seeds: int) -> list[np.ndarray]:
    """The newest checkpoint's leaves, restored onto this process's one device."""
    args = ["--task", "valve", "--method", METHOD, "--profile", "smoke", "--out", str(run_dir)]
    config = train.config_from_args(train.parse_args(args))
    iteration = it.make_iteration(config.iteration, seeds)
    like = jax.eval_shape(lambda keys: iteration.init(keys, None), jax.random.split(jax.random.key(0), seeds))
    state, _ = checkpoint.restore(run_dir, like, train.run_dict(config, seeds))
    return [raw(x) for x in jax.tree.leaves(state)]


def metric_rows(run_dir: Path) -> list[dict]:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in row.items() if not k.startswith("time/")} for row in rows]


def test_sharded_run_resumes_bitwise_and_matches_fewer_and_one_device(tmp_path):
    sharded, resumed = tmp_path / "sharded", tmp_path / "resumed"
    run_train(sharded, DEVICES, DEVICES)
    whole = checkpoint_arrays(sharded, DEVICES)

    # Resume from the checkpoint before the last: restored onto the 4 devices, it redoes the last cycle.
    shutil.copytree(sharded, resumed)
    last = checkpoint.latest_step(resumed)
    shutil.rmtree(resumed / "checkpoints" / str(last))
    (resumed / train.SUMMARY_FILE).unlink()
    run_train(resumed, DEVICES, DEVICES, "--resume")
    assert checkpoint.latest_step(resumed) == last
    for a, b in zip(checkpoint_arrays(resumed, DEVICES), whole, strict=True):
        np.testing.assert_array_equal(a, b)
    assert metric_rows(resumed) == metric_rows(sharded)

    # Two seeds use two of the four devices, one seed each as above: seeds 0 and 1 come out the same.
    pair = tmp_path / "pair"
    assert "2 seeds on 2 of the 4 devices" in run_train(pair, 2, DEVICES)
    for a, b in zip(checkpoint_arrays(pair, 2), whole, strict=True):
        np.testing.assert_array_equal(a, b[:2])
    pair_summary = json.loads((pair / train.SUMMARY_FILE).read_text())
    sharded_summary = json.loads((sharded / train.SUMMARY_FILE).read_text())
    assert pair_summary["eval_measure"] == sharded_summary["eval_measure"][:2]

    # One device, all four seeds in one program: the same run to float rounding.
    single = tmp_path / "single"
    run_train(single, DEVICES, 1)
    for a, b in zip(checkpoint_arrays(single, DEVICES), whole, strict=True):
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
        else:
            np.testing.assert_array_equal(a, b)
    for a, b in zip(metric_rows(single), metric_rows(sharded), strict=True):
        assert a.keys() == b.keys()
        values = [np.array([row[k] for k in sorted(row)], float) for row in (a, b)]  # null (no update yet): NaN
        np.testing.assert_allclose(*values, rtol=1e-4, atol=1e-6)


if __name__ == "__main__":
    check_compiled_programs(Path(sys.argv[1]))
