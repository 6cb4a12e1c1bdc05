"""`python -m experiments.sweep` in the smoke profile: every output file, --resume redoes nothing
finished, a larger --env-steps extends finished runs, and a directory holding another sweep is
refused untouched; a reset controller runs once per reset state of its task."""

import json

import numpy as np
import pytest

import envs
from experiments import sweep, train

METHODS = ("sac_state_vice_reset_free", "sac_state_true_resets")


def args(out, *extra, seeds=2, settings=("goal_examples=6",)):
    return [
        "--seeds",
        str(seeds),
        "--tasks",
        "valve",
        "--methods",
        *METHODS,
        "--profile",
        "smoke",
        "--no-progress",
        "--videos",
        "1",
        "--out",
        str(out),
        *(word for setting in settings for word in ("--set", setting)),
        *extra,
    ]


def test_smoke_sweep_writes_every_output_and_resumes_without_redoing(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert sweep.main(args(out)) == 0
    assert "plan: 2 runs of 2 seeds each" in capsys.readouterr().out  # the plan comes first
    for method in METHODS:
        for name in ("config.json", "metrics.jsonl", "metrics.csv", "summary.json", "checkpoints"):
            assert (out / "valve" / method / name).exists(), (method, name)
    with np.load(out / "valve" / METHODS[0] / "goal_examples.npz") as examples:
        assert len(examples["pixels"]) == 6  # the sweep's --set reached its runs
    assert (out / "valve" / METHODS[0] / "videos" / "eval_start_0.gif").exists()
    # Both methods are Fig. 4 cells, and the reset-free one also gives Fig. 5.
    for name in ("summary.md", "figures/fig4_valve.png", "figures/fig4_valve.md", "figures/fig5_valve.png"):
        assert (out / name).exists(), name
    capsys.readouterr()

    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("summary.json")}
    files = sorted(out.rglob("*"))
    assert sweep.main(args(out, "--resume", "--plan", "--env-steps", "30")) == 0
    assert capsys.readouterr().out.count("30 env steps per seed, 10 left") == 2
    assert sorted(out.rglob("*")) == files
    assert sweep.main(args(out, "--resume")) == 0
    assert capsys.readouterr().out.count("done already") == 2
    assert stamps == {p: p.stat().st_mtime_ns for p in out.rglob("summary.json")}

    assert sweep.main(args(out)) == 1
    assert "pass --resume" in capsys.readouterr().err
    assert sweep.main(args(out, "--resume", seeds=3)) == 1
    assert "holds another sweep (differs in seeds)" in capsys.readouterr().err
    assert sweep.main(args(out, "--resume", settings=())) == 1
    assert "holds another sweep (differs in set)" in capsys.readouterr().err
    assert stamps == {p: p.stat().st_mtime_ns for p in out.rglob("summary.json")}

    assert sweep.main(args(out, "--resume", "--env-steps", "40")) == 0
    assert "done already" not in capsys.readouterr().out
    for method in METHODS:
        summary = json.loads((out / "valve" / method / "summary.json").read_text())
        assert summary["env_steps"] == 40, method

    summary_path = out / "valve" / METHODS[0] / "summary.json"
    summary_path.write_text(summary_path.read_text()[:20])
    assert sweep.main(args(out, "--resume", "--env-steps", "40")) == 1
    assert f"{summary_path} is unreadable" in capsys.readouterr().err


def test_reset_controller_runs_toward_every_reset_state_of_its_task(tmp_path):
    planned = sweep.runs_per_reset_state(sweep.planned_runs(list(envs.TASKS), None, "7"))
    reset_controller = [r for r in planned if r.method == "reset_controller_vae"]
    per_task = {task: [r for r in reset_controller if r.task == task] for task in envs.TASKS}
    assert {task: len(runs) for task, runs in per_task.items()} == {"valve": 1, "beads": 1, "free_object": 3}
    assert len(envs.TASKS["free_object"].reset_goals) == 3
    assert sum(r.method == "r3l" for r in planned) == 3  # every other method runs once per task

    runs = [*per_task["valve"], *per_task["free_object"]]
    method_dir = tmp_path / "free_object" / "reset_controller_vae"
    assert [sweep.run_directory(tmp_path, r) for r in runs] == [
        tmp_path / "valve" / "reset_controller_vae",  # as sweeps wrote it before, so they still resume
        *(method_dir / f"reset_goal_{goal}" for goal in range(3)),
    ]
    parsed = sweep.parse_args(["--profile", "smoke"])
    argvs = [sweep.run_arguments(parsed, "smoke", r, sweep.run_directory(tmp_path, r)) for r in runs]
    configs = [train.config_from_args(train.parse_args(argv)) for argv in argvs]
    assert [c.iteration.reset_goal for c in configs] == [0, 0, 1, 2]


def test_a_run_of_one_reset_state_in_the_method_directory_is_refused_untouched(tmp_path, capsys):
    out = tmp_path / "sweep"
    method_dir = out / "free_object" / "reset_controller_vae"  # where sweeps ran reset state 0 alone
    method_dir.mkdir(parents=True)
    (method_dir / "config.json").write_text("{}")
    before = sorted(tmp_path.rglob("*"))
    argv = ["--seeds", "1", "--tasks", "free_object", "--methods", "reset_controller_vae", "--profile", "smoke"]
    assert sweep.main([*argv, "--out", str(out), "--resume"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and len(err.splitlines()) == 1
    assert f"move it to {method_dir / 'reset_goal_0'}/" in err
    assert sorted(tmp_path.rglob("*")) == before


def test_a_sweep_sets_no_reset_state(capsys):
    with pytest.raises(SystemExit):
        sweep.parse_args(["--set", "iteration.reset_goal=1"])
    assert "a sweep runs a reset controller toward every reset state of its task" in capsys.readouterr().err


def test_the_plan_names_every_run_its_budget_and_estimate_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "sweep"
    argv = ["--seeds", "3", "--tasks", "valve", "--methods", "r3l", "vice", "--profile", "cpu", "--plan"]
    assert sweep.main([*argv, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "plan: 2 runs of 3 seeds each" in text and "profile: cpu (--profile)" in text
    # 150 K env steps at the recorded 75.8 env steps/s per seed of 3 seeds on a 2-core CPU.
    (r3l,) = [line for line in text.splitlines() if "valve r3l" in line]
    assert r3l.endswith(" 150,000 env steps per seed, ~33 min")
    assert "wall clock: ~1 h 06 min of training, an estimate" in text
    assert f"figures: {out}/figures/ and {out}/summary.md" in text
    assert "no estimate" in sweep.plan_text(sweep.make_plan(sweep.parse_args(args(out))), sweep.parse_args(args(out)))
    assert list(tmp_path.iterdir()) == []


def test_a_plan_with_bad_arguments_fails_as_the_run_does_and_writes_nothing(tmp_path, capsys):
    argv = args(tmp_path / "sweep", settings=("iteration.turn_lenght=5",))
    assert sweep.main([*argv, "--plan"]) == 1
    planned = capsys.readouterr()
    assert sweep.main(argv) == 1
    run = capsys.readouterr()
    assert planned.err == run.err and planned.err.startswith("error: ") and len(planned.err.splitlines()) == 1
    assert list(tmp_path.iterdir()) == []
