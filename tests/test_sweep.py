"""`python -m experiments.sweep` in the smoke profile: every output file, --resume redoes nothing
finished, a larger --env-steps extends finished runs, and a directory holding another sweep is
refused untouched."""

import json

import numpy as np

from experiments import sweep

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
