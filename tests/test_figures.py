"""`experiments.figures`: the bootstrap interval against known distributions, Fig. 4's threshold crossing,
every output of a small synthetic sweep, a reset controller's reset states pooled into one method, and bad
input refused with one message and nothing written."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import train
from experiments.figures import __main__ as figures_cli
from experiments.figures import write_figures
from experiments.figures.drawing import method_colour
from experiments.figures.fig4 import FIG4_THRESHOLD, fig4_cells
from experiments.figures.fig5 import choose_fig5_method
from experiments.figures.runs import SMOOTHING_WINDOW, Run, Series, bootstrap_ci, steps_to_threshold
from r3l_jax import methods
from r3l_jax.run_log import MetricsWriter

ROOT = Path(__file__).resolve().parents[1]
SEEDS = 3
STARTS = 4
CYCLE = 50  # env steps per training record
EVAL_EVERY = 500
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------------------------------- bootstrap


def test_bootstrap_ci_covers_the_true_mean_about_95_percent_of_the_time():
    # 400 independent experiments of 30 seeds each, one per column: one vectorised call.
    values = np.random.default_rng(0).normal(3.0, 2.0, size=(30, 400))
    mean, low, high = bootstrap_ci(values, resamples=2000, rng=1)
    assert mean.shape == low.shape == high.shape == (400,)
    np.testing.assert_allclose(mean, values.mean(axis=0))
    assert np.all(low <= mean) and np.all(mean <= high)
    coverage = np.mean((low <= 3.0) & (3.0 <= high))
    assert 0.90 <= coverage <= 0.98, coverage


def test_bootstrap_ci_width_scales_like_one_over_sqrt_n():
    rng = np.random.default_rng(2)
    widths = {}
    for n in (16, 64):
        _, low, high = bootstrap_ci(rng.normal(0.0, 1.0, size=(n, 300)), resamples=2000, rng=3)
        widths[n] = np.mean(high - low)
    assert widths[16] / widths[64] == pytest.approx(2.0, rel=0.1)
    assert widths[64] == pytest.approx(2 * 1.96 / np.sqrt(64), rel=0.1)


def test_bootstrap_ci_one_seed_scalars_and_determinism():
    mean, low, high = bootstrap_ci(np.array([[0.5, 0.7, 0.9]]))
    np.testing.assert_array_equal(low, mean)
    np.testing.assert_array_equal(high, mean)
    samples = np.array([0.1, 0.4, 0.2, 0.9, 0.3])
    first, second = bootstrap_ci(samples, rng=7), bootstrap_ci(samples, rng=7)
    assert first == second and np.ndim(first[0]) == 0
    assert first[0] == pytest.approx(samples.mean())
    _, narrow_low, narrow_high = bootstrap_ci(samples, confidence=0.5, rng=7)
    assert first[1] < narrow_low <= narrow_high < first[2]
    with pytest.raises(ValueError):
        bootstrap_ci(np.zeros((0, 3)))


# ------------------------------------------------------------------------------------------- Fig. 4


def test_steps_to_threshold_needs_a_whole_window_below():
    steps = np.arange(1, 41) * CYCLE
    measure = np.where(steps < 1000, 5.0, 0.05)
    # The first window of 10 records all at or after step 1000 ends 9 records later.
    assert steps_to_threshold(steps, measure, 0.15, 10) == 1000 + 9 * CYCLE
    dip = np.full(40, 1.0)
    dip[5:8] = 0.0  # a dip shorter than the window does not count
    assert steps_to_threshold(steps, dip, 0.15, 10) is None
    assert steps_to_threshold(steps[:5], np.zeros(5), 0.15, 10) is None
    assert steps_to_threshold(steps, np.full(40, 0.5), 0.5, 10) is None  # strictly below


def test_fig4_cells_count_the_training_time_measure():
    def series(values, every):
        return Series(np.arange(1, len(values) + 1) * every, np.tile(values, (SEEDS, 1)))

    def run(method, evaluation, training, starts_late=False):
        empty = Series(np.zeros(0, np.int64), np.zeros((SEEDS, 0)))
        training = series(training, CYCLE)
        return Run("free_object", method, Path(method), True, 2000, series(evaluation, EVAL_EVERY), empty, training,
                   training_starts_late=starts_late)  # fmt: skip

    at_goal_from_10 = np.where(np.arange(40) < 10, 5.0, 0.05)
    runs = {
        # Every turn ends at the goal from its 11th on, while it still misses from some evaluation starts.
        "sac_state_true_resets": run("sac_state_true_resets", np.full(4, 0.3), at_goal_from_10),
        # Parks the object near the goal in training, and fails from the evaluation starts.
        "sac_pixels_vice_reset_free": run("sac_pixels_vice_reset_free", np.full(4, 0.7), np.full(40, 0.2)),
        # Resumed by a version that logs the measure: where it first fell below is unknown.
        "sac_state_vice_resets": run("sac_state_vice_resets", np.full(4, 0.1), np.zeros(40), starts_late=True),
    }
    cells = {cell.method: cell for cell in fig4_cells(runs)}
    assert cells["sac_state_true_resets"].steps == (10 + SMOOTHING_WINDOW) * CYCLE
    assert cells["sac_state_true_resets"].lowest == pytest.approx(0.05)
    assert cells["sac_state_true_resets"].last_evaluation == pytest.approx(0.3)
    assert cells["sac_pixels_vice_reset_free"].steps is None
    assert cells["sac_pixels_vice_reset_free"].lowest == pytest.approx(0.2)
    assert cells["sac_state_vice_resets"].steps is None and cells["sac_state_vice_resets"].lowest is None
    assert cells["sac_pixels_true_resets"].lowest is None
    outcomes = {method: cell.outcome for method, cell in cells.items()}
    assert len(outcomes) == 8 and set(outcomes) == {cell.name for cell in methods.FIG4_CELLS}
    assert outcomes["sac_state_true_resets"] == "reached"
    assert outcomes["sac_pixels_vice_reset_free"] == "not reached"
    assert outcomes["sac_state_vice_resets"] == "no training-time record"
    assert sum(o == "no run" for o in outcomes.values()) == 5


def test_fig5_method_choice():
    assert choose_fig5_method({"r3l", "vice", "vice_vae"}, "vice") == "vice"
    assert choose_fig5_method({"r3l", "vice_vae"}, "vice") == "vice_vae"
    assert choose_fig5_method({"r3l", "reset_controller_vae"}, "vice") is None
    assert choose_fig5_method({"r3l"}, "r3l") == "r3l"


def test_every_method_has_its_own_colour():
    colours = [method_colour(name) for name in methods.METHODS]
    assert len(set(colours)) == len(colours)
    assert method_colour("something_new") == method_colour("something_new")


# ------------------------------------------------------------------------------------- synthetic sweep


def write_run(run_dir: Path, train_curve, eval_curve, env_steps: int, complete: bool = True) -> None:
    """A run in `experiments.train`'s format: records built by its own `seed_means`."""
    rng = np.random.default_rng(len(str(run_dir)))
    offsets = np.linspace(-0.02, 0.02, SEEDS)
    run_dir.mkdir(parents=True)
    (run_dir / "config.json").write_text(json.dumps({"seeds": SEEDS}))

    def evaluation(step):
        measure = eval_curve(step) + offsets[:, None] + 0.01 * rng.standard_normal((SEEDS, STARTS))
        return {"eval/measure": measure, "eval/success": (measure < 0.26).astype(np.float32)}

    with MetricsWriter(run_dir, tensorboard=False) as writer:
        writer.write(0, train.seed_means(evaluation(0)))
        for step in range(CYCLE, env_steps + 1, CYCLE):
            measure = train_curve(step) + offsets
            # The mean over a turn's steps runs above its end: the figures count the end.
            metrics = {"forward/train/turn_end_measure": measure, "forward/train/eval_measure": measure + 1.0}
            metrics["forward/sac/alpha"] = np.ones(SEEDS)
            if step % EVAL_EVERY == 0:
                metrics |= evaluation(step)
            writer.write(step, train.seed_means(metrics))
    if complete:
        last = evaluation(env_steps)
        summary = {"task": run_dir.parent.name, "method": run_dir.name, "seeds": SEEDS, "env_steps": env_steps}
        summary |= {"eval_measure": last["eval/measure"].tolist(), "eval_success": last["eval/success"].tolist()}
        (run_dir / "summary.json").write_text(json.dumps(summary))


def decaying(start: float, end: float, scale: float = 800.0):
    return lambda step: end + (start - end) * np.exp(-step / scale)


def make_sweep(sweep: Path) -> Path:
    write_run(sweep / "valve/r3l", decaying(2.0, 0.1), decaying(2.0, 0.2), 2000)
    write_run(sweep / "valve/vice", decaying(2.0, 0.1), decaying(2.0, 1.0), 2000)
    write_run(sweep / "valve/vice_vae", decaying(2.0, 0.1), decaying(2.0, 0.8), 1000, complete=False)
    write_run(sweep / "free_object/r3l", decaying(1.0, 0.1), decaying(1.0, 0.3), 2000)
    write_run(sweep / "free_object/vice", decaying(1.0, 0.1), decaying(1.0, 0.9), 2000)
    # Its turns end at the goal from step 1000 on.
    write_run(sweep / "free_object/sac_state_true_resets", lambda s: 5.0 if s < 1000 else 0.05, decaying(1, 0.2), 2000)
    write_run(sweep / "free_object/sac_pixels_vice_reset_free", lambda s: 0.5, decaying(1.0, 0.9), 2000)
    write_run(sweep / "free_object/sac_state_true_reset_free", decaying(1.0, 0.3), decaying(1, 0.5), 1000, False)
    return sweep


@pytest.fixture(scope="module")
def sweep(tmp_path_factory) -> Path:
    return make_sweep(tmp_path_factory.mktemp("sweep") / "demo")


@pytest.fixture(scope="module")
def drawn(sweep) -> list[Path]:
    return write_figures(sweep)


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


EXPECTED = {
    "fig7.png",
    "fig7_valve.png",
    "fig7_valve.csv",
    "fig7_free_object.png",
    "fig7_free_object.csv",
    "fig7_final.md",
    "fig7_final.csv",
    "fig4_free_object.png",
    "fig4_free_object.csv",
    "fig4_free_object.md",
    "fig5_valve.png",
    "fig5_valve.csv",
    "fig5_free_object.png",
    "fig5_free_object.csv",
}


def test_write_figures_writes_every_output(sweep, drawn):
    out = sweep / "figures"
    assert drawn[-1] == sweep / "summary.md"
    assert {p.name for p in drawn[:-1]} == EXPECTED and all(p.parent == out for p in drawn[:-1])
    assert {p.name for p in out.iterdir()} == EXPECTED
    assert not list(sweep.glob(".figures-*"))  # the staging directory is gone
    for png in out.glob("*.png"):
        assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 5000


def test_fig7_csv_and_final_table(sweep, drawn):
    rows = read_csv(sweep / "figures/fig7_valve.csv")
    assert [r["method"] for r in rows[:1]] == ["r3l"]
    assert {r["method"] for r in rows} == {"r3l", "vice", "vice_vae"}
    r3l = [r for r in rows if r["method"] == "r3l"]
    assert [int(r["step"]) for r in r3l] == list(range(0, 2001, EVAL_EVERY))
    assert all(int(r["n_seeds"]) == SEEDS and float(r["low"]) <= float(r["mean"]) <= float(r["high"]) for r in r3l)
    # The last evaluation of the incomplete run is where it stopped.
    assert int([r for r in rows if r["method"] == "vice_vae"][-1]["step"]) == 1000
    final = read_csv(sweep / "figures/fig7_final.csv")
    r3l_final = next(r for r in final if r["task"] == "valve" and r["method"] == "r3l")
    assert float(r3l_final["mean"]) == pytest.approx(float(r3l[-1]["mean"]))
    assert {(r["method"], r["complete"]) for r in final if r["task"] == "valve"} == {
        ("r3l", "1"),
        ("vice", "1"),
        ("vice_vae", "0"),
    }
    assert "VICE + VAE (incomplete)" in (sweep / "figures/fig7_final.md").read_text()
    # Fig. 4 cells are not Fig. 7 lines.
    assert {r["method"] for r in read_csv(sweep / "figures/fig7_free_object.csv")} == {"r3l", "vice"}


def test_fig4_outputs(sweep, drawn):
    rows = {r["method"]: r for r in read_csv(sweep / "figures/fig4_free_object.csv")}
    assert len(rows) == 8
    assert rows["sac_state_true_resets"]["outcome"] == "reached"
    # The first trailing window wholly from step 1000 on ends 9 records later.
    reached = 1000 + (SMOOTHING_WINDOW - 1) * CYCLE
    assert rows["sac_state_true_resets"]["steps_to_threshold"] == str(reached)
    assert rows["sac_pixels_vice_reset_free"]["outcome"] == "not reached"
    assert rows["sac_pixels_vice_reset_free"]["steps_to_threshold"] == ""
    assert float(rows["sac_pixels_vice_reset_free"]["lowest_training_measure"]) == pytest.approx(0.5)
    assert float(rows["sac_pixels_vice_reset_free"]["last_evaluation_measure"]) > FIG4_THRESHOLD
    assert rows["sac_state_true_reset_free"]["complete"] == "0"
    assert rows["sac_pixels_true_resets"]["outcome"] == "no run"
    assert rows["sac_pixels_true_resets"]["lowest_training_measure"] == ""
    table = (sweep / "figures/fig4_free_object.md").read_text()
    assert f"{reached:,}" in table and "not reached (incomplete)" in table and "no run" in table


def test_fig5_outputs(sweep, drawn):
    rows = read_csv(sweep / "figures/fig5_free_object.csv")
    assert {r["method"] for r in rows} == {"vice"} and {r["measure"] for r in rows} == {"training", "evaluation"}
    training = [int(r["step"]) for r in rows if r["measure"] == "training"]
    # Trailing windows of 10 records of 50 env steps: the first ends at step 500.
    assert training[0] == SMOOTHING_WINDOW * CYCLE and training[-1] == 2000


def test_summary_links_every_file(sweep, drawn):
    text = (sweep / "summary.md").read_text()
    for name in EXPECTED - {"fig7_final.md", "fig4_free_object.md"}:
        assert f"(figures/{name})" in text, name
    assert "| valve | `vice_vae` | 3 | 1,000 | incomplete |" in text
    assert "R3L" in text and "not reached" in text


def test_out_dir_takes_everything(sweep, tmp_path):
    written = write_figures(sweep, tmp_path / "elsewhere")
    assert written[-1] == tmp_path / "elsewhere" / "summary.md"
    assert "![Fig. 7, all tasks](fig7.png)" in written[-1].read_text()


# ------------------------------------------------------------------------------------ reset states


RESET_CONTROLLER = "free_object/reset_controller_vae"


def final_evaluations(run_dir: Path) -> np.ndarray:
    """Each seed's last evaluation measure, read straight from the run's metrics."""
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    last = [r for r in records if "eval/measure/seed_0" in r][-1]
    return np.array([last[f"eval/measure/seed_{i}"] for i in range(SEEDS)])


def test_reset_controller_is_one_method_over_seeds_of_every_reset_state(tmp_path):
    sweep = tmp_path / "reset"
    for goal, end in enumerate((0.3, 0.5, 0.7)):  # a reset state each, apart enough that pooling shows
        write_run(sweep / RESET_CONTROLLER / f"reset_goal_{goal}", decaying(1, 0.1), decaying(1.0, end), 1000)
    write_run(sweep / "valve/reset_controller_vae", decaying(2, 0.1), decaying(2.0, 0.5), 1000)  # one reset state
    write_figures(sweep)

    samples = np.concatenate([final_evaluations(sweep / RESET_CONTROLLER / f"reset_goal_{g}") for g in range(3)])
    rows = read_csv(sweep / "figures/fig7_free_object.csv")
    assert {r["method"] for r in rows} == {"reset_controller_vae"}
    assert {(r["n_seeds"], r["reset_states"]) for r in rows} == {(str(3 * SEEDS), "3")}
    assert float(rows[-1]["mean"]) == pytest.approx(samples.mean())
    final = {r["task"]: r for r in read_csv(sweep / "figures/fig7_final.csv")}
    assert float(final["free_object"]["mean"]) == pytest.approx(samples.mean())
    assert (final["free_object"]["n_seeds"], final["free_object"]["complete"]) == (str(3 * SEEDS), "1")
    assert (final["valve"]["n_seeds"], final["valve"]["reset_states"]) == (str(SEEDS), "")
    table = (sweep / "figures/fig7_final.md").read_text()
    assert "| free_object | Reset Controller + VAE (mean of 3 reset states) | 1,000 |" in table
    assert "| valve | Reset Controller + VAE | 1,000 |" in table and "different lengths" not in table
    summary = (sweep / "summary.md").read_text()
    assert "| free_object | `reset_controller_vae/reset_goal_2` | 3 | 1,000 | complete |" in summary


def test_reset_states_run_to_different_lengths_or_not_at_all(tmp_path):
    sweep = tmp_path / "reset"
    write_run(sweep / RESET_CONTROLLER / "reset_goal_0", decaying(1, 0.1), decaying(1.0, 0.3), 2000)
    write_run(sweep / RESET_CONTROLLER / "reset_goal_2", decaying(1, 0.1), decaying(1.0, 0.7), 1000, complete=False)
    write_figures(sweep)  # reset state 1 has not started

    rows = read_csv(sweep / "figures/fig7_free_object.csv")
    assert int(rows[-1]["step"]) == 1000 and rows[-1]["n_seeds"] == str(2 * SEEDS)
    final = read_csv(sweep / "figures/fig7_final.csv")[0]
    assert (final["step"], final["complete"], final["reset_states"]) == ("1000", "0", "2")
    table = (sweep / "figures/fig7_final.md").read_text()
    assert "Reset Controller + VAE (2 of 3 reset states) (incomplete) | 1,000 |" in table
    assert "`reset_goal_0/` 2,000, `reset_goal_2/` 1,000): drawn up to 1,000 env steps" in table
    assert "drawn up to 1,000 env steps" in (sweep / "summary.md").read_text()


def test_a_run_in_the_free_objects_method_directory_is_one_of_three_reset_states(tmp_path):
    sweep = tmp_path / "before"  # as sweeps wrote it before they ran every reset state
    write_run(sweep / RESET_CONTROLLER, decaying(1, 0.1), decaying(1.0, 0.3), 500)
    write_figures(sweep)
    assert "Reset Controller + VAE (1 of 3 reset states) (incomplete)" in (sweep / "figures/fig7_final.md").read_text()


@pytest.mark.parametrize(
    "layout, message",
    [
        (("free_object/reset_controller_vae/reset_goal_3",), "has 3 reset states, no reset state 3"),
        (("valve/r3l/reset_goal_0",), "r3l on valve has 0 reset states"),
        ((RESET_CONTROLLER, RESET_CONTROLLER + "/reset_goal_1"), "holds a run of its own beside its reset states'"),
    ],
)
def test_reset_states_it_cannot_place_one_message_nothing_written(tmp_path, capsys, layout, message):
    sweep = tmp_path / "bad"
    for run_dir in layout:
        write_run(sweep / run_dir, decaying(1, 0.1), decaying(1.0, 0.3), 500)
    before = sorted(tmp_path.rglob("*"))
    assert figures_cli.main([str(sweep)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and len(err.splitlines()) == 1
    assert sorted(tmp_path.rglob("*")) == before


# ------------------------------------------------------------------------------------------- bad input


def corrupt_sweep(tmp_path: Path) -> Path:
    sweep = tmp_path / "bad"
    write_run(sweep / "valve/r3l", decaying(2, 0.1), decaying(2, 0.2), 500)
    write_run(sweep / "valve/vice", decaying(2, 0.1), decaying(2, 1.0), 500)
    path = sweep / "valve/vice/metrics.jsonl"
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(lines[:2] + ['{"step": 10, "eval/meas\n'] + lines[2:]))
    return sweep


@pytest.mark.parametrize(
    "case, message",
    [("missing", "no such directory"), ("empty", "holds no run directories"), ("corrupt", "metrics.jsonl:3")],
)
def test_bad_input_one_message_nothing_written(tmp_path, capsys, case, message):
    sweep = {"missing": tmp_path / "nope", "empty": tmp_path / "empty"}.get(case)
    if case == "empty":
        (sweep / "valve").mkdir(parents=True)
    if case == "corrupt":
        sweep = corrupt_sweep(tmp_path)
    before = sorted(tmp_path.rglob("*"))
    assert figures_cli.main([str(sweep)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and len(err.splitlines()) == 1
    assert sorted(tmp_path.rglob("*")) == before


def test_cli_refuses_a_corrupt_line_and_draws_a_cut_final_one(tmp_path):
    sweep = corrupt_sweep(tmp_path)
    command = [sys.executable, "-m", "experiments.figures", str(sweep)]
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 1 and "corrupt metrics record" in result.stderr
    assert not (sweep / "figures").exists() and not (sweep / "summary.md").exists()
    # A final line cut short by a crash is a running run's normal state: dropped, and the rest drawn.
    path = sweep / "valve/vice/metrics.jsonl"
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(lines[:2] + lines[3:]) + '{"step": 55')
    written = write_figures(sweep)
    assert (sweep / "figures/fig7_valve.png").exists() and written[-1] == sweep / "summary.md"
