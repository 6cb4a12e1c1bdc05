"""`python -m experiments.train`: a run killed with SIGKILL and resumed ends bitwise equal to an
uninterrupted one; mismatched, damaged and existing run directories are refused; bad input exits
with one clear message."""

import functools
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from experiments import evaluate, train
from experiments.profiles import ADDED_FIELDS, REMOVED_FIELDS
from r3l_jax import checkpoint, provenance

ARGS = [
    "--task",
    "valve",
    "--method",
    "vice_vae",
    "--seeds",
    "2",
    "--profile",
    "smoke",
    "--no-progress",
    "--videos",
    "0",
]
ROOT = Path(__file__).resolve().parents[1]


def start_cli(out: Path, stderr_path: Path, *extra: str) -> subprocess.Popen:
    command = [sys.executable, "-m", "experiments.train", *ARGS, "--out", str(out), *extra]
    with open(stderr_path, "w") as stderr:
        return subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=stderr)


def final_state(run_dir: Path):
    step = checkpoint.latest_step(run_dir)
    return step, sorted((run_dir / "checkpoints" / str(step)).rglob("*"))


def checkpoint_arrays(run_dir: Path) -> list[np.ndarray]:
    config = train.config_from_args(train.parse_args([*ARGS, "--out", str(run_dir), "--env-steps", "40"]))
    wanted = train.run_dict(config, 2)
    iteration = train.it.make_iteration(config.iteration, 2)
    one_vae = train.vae.init(iteration.networks.vae, jax.random.key(0))
    like = jax.eval_shape(
        lambda k: iteration.init(k, jax.tree.map(lambda x: jax.numpy.stack([x, x]), one_vae)),
        jax.random.split(jax.random.key(0), 2),
    )
    state, _ = checkpoint.restore(run_dir, like, wanted, ignore=train.RESUMABLE_CHANGES)
    return [
        np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x)
        for x in jax.tree.leaves(state)
    ]


@pytest.fixture(scope="module")
def whole(tmp_path_factory) -> Path:
    """An uninterrupted 40-step run: what a killed-and-resumed or an extended run must equal."""
    out = tmp_path_factory.mktemp("whole") / "run"
    assert train.main([*ARGS, "--out", str(out), "--env-steps", "40"]) == 0
    return out


def test_sigkill_then_resume_equals_an_uninterrupted_run(whole, tmp_path, capsys):
    broken = tmp_path / "broken"
    process = start_cli(broken, tmp_path / "stderr.txt", "--env-steps", "40")
    deadline = time.time() + 600
    while checkpoint.latest_step(broken) is None and time.time() < deadline and process.poll() is None:
        time.sleep(0.2)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    stopped_at = checkpoint.latest_step(broken)
    assert stopped_at is not None and stopped_at < 40, (tmp_path / "stderr.txt").read_text()
    # Resumed in this process, which built the same program for `whole`: only the killed run pays
    # a second compile.
    assert train.main([*ARGS, "--out", str(broken), "--env-steps", "40", "--resume"]) == 0
    assert checkpoint.latest_step(broken) == checkpoint.latest_step(whole) == 40
    for a, b in zip(checkpoint_arrays(whole), checkpoint_arrays(broken), strict=True):
        np.testing.assert_array_equal(a, b)
    steps = [json.loads(line)["step"] for line in (broken / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(set(steps)), "a resumed run must not repeat metric rows"

    # The same directory with another config is refused, naming the key, and nothing is touched.
    before = final_state(broken)
    assert train.main([*ARGS, "--out", str(broken), "--env-steps", "40", "--replay-capacity", "999", "--resume"]) == 1
    assert "iteration.replay_capacity: checkpoint" in capsys.readouterr().err
    assert train.main([*ARGS, "--out", str(broken), "--env-steps", "40", "--set", "vae_steps=4", "--resume"]) == 1
    assert "vae_steps: checkpoint 3, this run 4" in capsys.readouterr().err
    assert train.main([*ARGS, "--out", str(broken), "--env-steps", "20", "--resume"]) == 1
    assert "has run 40 env steps already, more than --env-steps 20" in capsys.readouterr().err
    assert train.main([*ARGS, "--out", str(broken), "--env-steps", "40"]) == 1
    assert "pass --resume" in capsys.readouterr().err
    assert final_state(broken) == before

    # A damaged checkpoint is refused by name, not with a traceback.
    (broken / "checkpoints" / "40" / checkpoint.MANIFEST / checkpoint.MANIFEST_FILE).write_text("{not json")
    assert train.main([*ARGS, "--out", str(broken), "--env-steps", "40", "--resume"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.splitlines()[-1].startswith("error: ") and "manifest.json" in err


def test_a_checkpoint_evaluated_again_gives_the_numbers_the_run_logged(whole, tmp_path, capsys):
    run_dir = tmp_path / "copy"
    shutil.copytree(whole, run_dir)
    assert evaluate.main([str(run_dir), "--videos", "1"]) == 0
    record = json.loads((run_dir / "evaluations" / "40.json").read_text())
    summary = json.loads((run_dir / train.SUMMARY_FILE).read_text())
    assert (record["eval_measure"], record["eval_success"]) == (summary["eval_measure"], summary["eval_success"])
    assert (run_dir / "videos" / "40" / "eval_start_0.gif").exists()
    err = capsys.readouterr().err  # not a terminal: the stage's lines, but no bar
    assert "compiling and running the evaluation (2 seeds x 8 starts): " in err and "\r" not in err
    assert evaluate.main([str(run_dir), "--videos", "0"]) == 1  # it never replaces what it wrote
    assert "40.json exists already" in capsys.readouterr().err
    assert evaluate.main([str(run_dir), "--step", "7"]) == 1
    assert "no checkpoint at step 7; it has 35, 40" in capsys.readouterr().err


def test_config_and_summary_record_the_code_that_made_the_run(whole):
    config = json.loads((whole / train.CONFIG_FILE).read_text())
    summary = json.loads((whole / train.SUMMARY_FILE).read_text())
    assert config[train.PROVENANCE] == summary[train.PROVENANCE]
    (record,) = config[train.PROVENANCE]
    commit, _ = provenance.git_state()
    assert record["commit"] == commit and record["from_env_step"] == 0
    assert record["versions"] == provenance.package_versions()
    # The checkpoints hold the config alone: what a resume compares.
    assert train.PROVENANCE not in checkpoint.load_config(whole)


def provenance_of(run_dir: Path) -> list[dict]:
    return json.loads((run_dir / train.CONFIG_FILE).read_text())[train.PROVENANCE]


def forget_later_fields(run_dir: Path) -> None:
    """Make `run_dir` look written before `iteration.overlap_physics`, the `ADDED_FIELDS` and the
    provenance existed, those fields that hold their old value (a run with another value cannot
    predate its key), and while the `REMOVED_FIELDS` still existed, with values no profile had."""
    stored_configs = (run_dir / "checkpoints").glob(f"*/{checkpoint.CONFIG}/{checkpoint.CONFIG_FILE}")
    for path in [run_dir / train.CONFIG_FILE, *stored_configs]:
        stored = json.loads(path.read_text())
        stored.pop(train.PROVENANCE, None)
        for dotted in REMOVED_FIELDS:
            *parents, name = dotted.split(".")
            functools.reduce(dict.__getitem__, parents, stored)[name] = 77
        for dotted in ("iteration.overlap_physics", *ADDED_FIELDS):
            *parents, name = dotted.split(".")
            group = functools.reduce(dict.__getitem__, parents, stored)
            if dotted not in ADDED_FIELDS or group[name] == ADDED_FIELDS[dotted]:
                group.pop(name)
        path.write_text(json.dumps(stored))


def test_a_finished_run_resumed_with_more_env_steps_equals_the_longer_run(whole, tmp_path):
    extended = tmp_path / "extended"
    assert train.main([*ARGS, "--out", str(extended), "--env-steps", "20"]) == 0
    forget_later_fields(extended)  # their absence must not block the resume
    resume = [*ARGS, "--out", str(extended), "--env-steps", "40", "--resume"]
    # An absent added field reads as the value runs had before it: any other value is refused.
    assert train.main([*resume, "--vae-encoder-head", "keypoints"]) == 1
    assert train.main([*resume, "--set", "iteration.rnd_weights=2,1"]) == 1
    # Given only --out, a resume reads the rest from the run's config.json.
    assert train.main(["--out", str(extended), "--env-steps", "40", "--resume", "--no-progress", "--videos", "0"]) == 0
    for a, b in zip(checkpoint_arrays(whole), checkpoint_arrays(extended), strict=True):
        np.testing.assert_array_equal(a, b)
    assert json.loads((extended / train.SUMMARY_FILE).read_text())["env_steps"] == 40
    assert [r["from_env_step"] for r in provenance_of(extended)] == [20]
    # Resumed at its last step, a run only evaluates and writes its summary again; a run made at
    # another commit resumes, and each resume adds its own record.
    config = json.loads((extended / train.CONFIG_FILE).read_text())
    config[train.PROVENANCE][0] |= {"commit": "f" * 40, "dirty": True}
    (extended / train.CONFIG_FILE).write_text(json.dumps(config))
    assert train.main([*ARGS, "--out", str(extended), "--env-steps", "40", "--resume"]) == 0
    history = provenance_of(extended)
    assert [(r["commit"], r["from_env_step"]) for r in history] == [("f" * 40, 20), (provenance.git_state()[0], 40)]
    assert json.loads((extended / train.SUMMARY_FILE).read_text())[train.PROVENANCE] == history


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--task", "cube", "--method", "r3l", "--out", "x"], "invalid choice: 'cube'"),
        (["--task", "valve", "--method", "nope", "--out", "x"], "invalid choice: 'nope'"),
        (["--task", "valve", "--method", "r3l", "--seeds", "0", "--out", "x"], "--seeds must be >= 1"),
        (["--task", "valve", "--method", "r3l", "--profile", "fast", "--out", "x"], "invalid choice: 'fast'"),
        (["--task", "valve", "--method", "r3l", "--vae-encoder-head", "pool", "--out", "x"], "invalid choice: 'pool'"),
        (["--task", "valve", "--method", "reset_controller_vae", "--reset-goal", "3", "--out", "x"], "--reset-goal"),
        (["--out", "x"], "--task and --method are required, but with --resume"),
        (["--task", "valve", "--out", "x", "--resume"], "--task and --method are required"),
        (["--out", "x", "--resume", "--profile", "cpu"], "a run resumed from its config.json keeps its own"),
    ],
)
def test_bad_arguments_exit_with_one_message(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        train.parse_args(argv)
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_overrides_reach_the_run_config():
    argv = ["--task", "valve", "--method", "r3l", "--out", "x", "--profile", "paper", "--replay-capacity", "1000"]
    argv += ["--checkpoint-every", "7", "--conv-dtype", "bfloat16", "--env-steps", "300"]
    argv += ["--vae-encoder-head", "keypoints"]
    config = train.config_from_args(train.parse_args(argv))
    assert (config.iteration.replay_capacity, config.checkpoint_every, config.env_steps) == (1000, 7, 300)
    assert config.iteration.learner.conv_dtype == "bfloat16"
    assert config.iteration.learner.vae.encoder_head == "keypoints"
    assert config.eval_every == 15  # 20 evaluations of the overridden length
    config = train.config_from_args(train.parse_args([*argv, "--eval-every", "100"]))
    assert (config.env_steps, config.eval_every) == (300, 100)
    for flag in ("--replay-capacity", "--checkpoint-every", "--env-steps", "--eval-every"):
        bad = train.parse_args(["--task", "valve", "--method", "r3l", "--out", "x", flag, "0"])
        with pytest.raises(ValueError, match=f"{flag[2:].replace('-', '_')} must be >= 1"):
            train.config_from_args(bad)


def test_settings_reach_the_run_config_by_their_declared_types():
    argv = ["--task", "valve", "--method", "r3l", "--out", "x", "--profile", "paper"]
    settings = {
        "iteration.turn_length": ("100", 100),
        "iteration.learner.sac.hidden": ("256,128", (256, 128)),
        "iteration.learner.sac.learning_rate": ("1e-4", 1e-4),
        "iteration.learner.sac.target_entropy": ("none", None),
        "iteration.learner.vice.mixup": ("labels_only", "labels_only"),
        "iteration.shared_replay": ("False", False),
        "vae_steps": ("1e4", 10_000),
    }
    for key, (text, _) in settings.items():
        argv += ["--set", f"{key}={text}"]
    stored = checkpoint.config_to_dict(train.config_from_args(train.parse_args(argv)))
    for key, (_, value) in settings.items():
        got = functools.reduce(dict.__getitem__, key.split("."), stored)
        assert got == (list(value) if isinstance(value, tuple) else value), key
    assert stored["iteration"]["learner"]["sac"]["batch_size"] == 256  # the rest stays the profile's


@pytest.mark.parametrize(
    "setting, message",
    [
        ("iteration.learner.sac.lr=1", "did you mean iteration.learner.sac.tau?"),
        ("iteration.learner.rnd.hiden=8", "the settings of iteration.learner.rnd: conv_filters, hidden,"),
        ("iteration.learner=1", "a group of settings; set one of them: action_dim, sac.*"),
        ("iteration.learner.sac.obs=none", "what a network observes"),
        ("iteration.replay_capacity=10", "use --replay-capacity"),
        ("iteration.turn_length=1.5", "must be a whole number"),
        ("iteration.turn_length=0", "turn_length must be >= 1"),
        ("iteration.learner.sac.batch_size=0", "SACConfig.batch_size must be > 0, got 0"),
        ("iteration.learner.rnd.hidden=512,0", "RNDConfig.hidden must be > 0 (each), got (512, 0)"),
        ("iteration.learner.sac.tau=0", "SACConfig.tau must be in (0, 1]"),
        ("iteration.learner.vice.mixup=both", "must be one of images_and_labels, labels_only, none"),
        ("iteration.shared_replay=maybe", "must be true or false"),
        ("iteration.turn_length", "--set takes KEY=VALUE"),
    ],
)
def test_bad_settings_exit_with_one_message_and_write_nothing(setting, message, tmp_path, capsys):
    out = tmp_path / "run"
    assert train.main(["--task", "valve", "--method", "r3l", "--out", str(out), "--set", setting]) == 1
    err = capsys.readouterr().err
    assert message in err and err.count("error:") == 1 and "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize(
    "stored, message",
    [
        (None, "holds no config.json: no run to resume"),
        ({"seeds": 2, "iteration": {"bogus": 1}}, "config.iteration has keys this version does not know: bogus"),
        ({"seeds": 2, "iteration": {"turn_length": 0}}, "turn_length must be >= 1"),
    ],
)
def test_a_resume_from_a_missing_or_foreign_config_json_is_refused_untouched(stored, message, tmp_path, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    if stored is not None:
        (run_dir / train.CONFIG_FILE).write_text(json.dumps(stored))
    before = sorted((p.name, p.read_bytes()) for p in run_dir.iterdir())
    assert train.main(["--out", str(run_dir), "--resume"]) == 1
    assert message in capsys.readouterr().err
    assert sorted((p.name, p.read_bytes()) for p in run_dir.iterdir()) == before


def test_a_run_made_before_the_claw_collided_resumes_only_with_its_old_model(tmp_path, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    stored = train.run_dict(train.config_from_args(train.parse_args([*ARGS, "--out", str(run_dir)])), 2)
    del stored["iteration"]["contacts"]  # written before the model had a version
    (run_dir / train.CONFIG_FILE).write_text(json.dumps(stored))
    before = (run_dir / train.CONFIG_FILE).read_bytes()
    assert train.main([*ARGS, "--out", str(run_dir), "--resume"]) == 1
    error = capsys.readouterr().err
    assert 'iteration.contacts: checkpoint "object", this run "claw"' in error and error.count("\n") == 1
    assert (run_dir / train.CONFIG_FILE).read_bytes() == before
    # Resumed from its config.json alone, it goes on with the model it was made with.
    assert train.stored_run(run_dir)[0].iteration.contacts == "object"


def test_goal_images_for_a_state_method_are_refused(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    args = [
        "--task",
        "valve",
        "--method",
        "sac_state_vice_resets",
        "--profile",
        "smoke",
        "--no-progress",
        "--out",
        str(tmp_path / "run"),
        "--goal-images",
        str(photos),
    ]
    assert train.main(args) == 1


def smoke_config(method: str, *settings: str) -> train.RunConfig:
    args = [*ARGS[:3], method, *ARGS[4:], "--out", "unused", *(a for s in settings for a in ("--set", s))]
    return train.config_from_args(train.parse_args(args))


def test_a_vae_pretrained_once_is_read_from_the_cache_by_another_method_bit_for_bit(tmp_path, monkeypatch):
    cache, run_a, run_b = tmp_path / "vaes", tmp_path / "a", tmp_path / "b"
    run_a.mkdir(), run_b.mkdir()
    first = smoke_config("vice_vae")
    trained = train.pretrained_vae(run_a, first, train.it.make_iteration(first.iteration, 1), False, cache)
    (entry,) = cache.glob("*.msgpack")
    assert json.loads(entry.with_suffix(".json").read_text()) == train.vae_identity(first)

    def not_again(*_args, **_kwargs):
        raise AssertionError("the cached VAE was trained again")

    monkeypatch.setattr(train.vae, "pretrain", not_again)
    monkeypatch.setattr(train.goal_data, "make_random_state_images", not_again)
    second = smoke_config("r3l")
    read = train.pretrained_vae(run_b, second, train.it.make_iteration(second.iteration, 1), False, cache)
    for a, b in zip(jax.tree.leaves(trained), jax.tree.leaves(read), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert list(run_b.iterdir()) == []  # no images rendered for it
    other = smoke_config("r3l", "iteration.learner.vae.learning_rate=0.002")
    assert train.vae_cache_entry(cache, other) != entry


def test_a_cache_entry_that_holds_no_vae_of_the_run_is_named_and_left_untouched(tmp_path):
    config = smoke_config("vice_vae")
    iteration = train.it.make_iteration(config.iteration, 1)
    entry = train.vae_cache_entry(tmp_path, config)
    for damage in (b"not a VAE", train.flax.serialization.to_bytes({"params": np.zeros(3)})):
        entry.write_bytes(damage)
        with pytest.raises(train.RunError, match="does not hold this run's pretrained VAE") as error:
            train.pretrained_vae(tmp_path / "run", config, iteration, False, tmp_path)
        assert str(entry) in str(error.value) and entry.read_bytes() == damage


def test_a_resumed_run_shares_its_vae_through_the_cache_once(tmp_path):
    config = smoke_config("vice_vae")
    iteration = train.it.make_iteration(config.iteration, 1)
    state = train.vae.init(iteration.networks.vae, jax.random.key(5))
    train.share_vae(tmp_path, config, state)
    entry = train.vae_cache_entry(tmp_path, config)
    stored = entry.read_bytes()
    train.share_vae(tmp_path, config, train.vae.init(iteration.networks.vae, jax.random.key(6)))
    assert entry.read_bytes() == stored  # the first one stays
    read = train.cached_vae(entry, jax.eval_shape(lambda: state))
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(read), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
