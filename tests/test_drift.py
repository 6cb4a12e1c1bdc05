"""`python -m envs.drift`: the free object's gap to the walls, and the drift table under random actions."""

import json
import math

import numpy as np
import pytest

from envs import drift, free_object


def test_wall_clearance_is_the_nearest_prong_ends_gap_to_a_wall():
    reach = free_object.PRONG_TIP_RADIUS + free_object.PRONG_RADIUS
    # At the centre, a prong along +x: its end is `reach` from the centre, the walls are WALL_FACE away.
    assert float(free_object.wall_clearance(np.array([0.0, 0.0, 0.0]))) == pytest.approx(free_object.WALL_FACE - reach)
    # Pushed against the +x wall along that prong; a half turn points a gap between two prongs at the
    # wall instead, whose prong ends are then cos(60 deg) as far out along x.
    touching = np.array([free_object.WALL_FACE - reach, 0.0, 0.0])
    assert float(free_object.wall_clearance(touching)) == pytest.approx(0.0, abs=1e-7)
    turned = touching + np.array([0.0, 0.0, math.pi])
    expected = free_object.WALL_FACE - free_object.PRONG_RADIUS - (touching[0] + free_object.PRONG_TIP_RADIUS / 2)
    assert float(free_object.wall_clearance(turned)) == pytest.approx(expected, abs=1e-6)


def test_random_actions_move_the_free_object_off_its_start_and_each_row_averages_a_window(tmp_path):
    out = tmp_path / "drift.json"
    drift.main(
        [
            "--task",
            "free_object",
            "--envs",
            "2",
            "--steps",
            "60",
            "--window",
            "30",
            "--turn-length",
            "30",
            "--out",
            str(out),
        ]
    )
    rows = json.loads(out.read_text())["rows"]
    assert [row["env steps"] for row in rows] == [30, 60]
    assert list(rows[0]) == ["env steps", *drift.COLUMNS]
    for row in rows:
        for name in ("success", "within 3 cm of centre", "at a wall"):
            assert 0.0 <= row[name] <= 1.0
    # The training start is the object at rest at the centre: random steps push it off, and further.
    assert 0.0 < rows[0]["distance from centre (m)"] < rows[1]["distance from centre (m)"]


@pytest.mark.parametrize(
    "argv", [["--steps", "10", "--window", "3", "--turn-length", "1"], ["--steps", "120", "--window", "120"]]
)
def test_windows_that_do_not_divide_the_steps_or_hold_whole_turns_are_refused(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        drift.parse_args(argv)
    assert exit_info.value.code == 2
    assert "must be a multiple of" in capsys.readouterr().err


def test_the_diagnostics_say_how_far_the_object_is_from_the_goal_and_whether_a_prong_touches_a_wall():
    reach = free_object.PRONG_TIP_RADIUS + free_object.PRONG_RADIUS
    at_goal = free_object.diagnostics({"object_pose": np.asarray(free_object.GOAL)})
    assert {k: float(v) for k, v in at_goal.items()} == {"goal_distance": 0.0, "yaw_error": 0.0, "at_wall": 0.0}
    # Against the +x wall with a prong along +x: a quarter turn from the goal's yaw.
    at_wall = free_object.diagnostics({"object_pose": np.array([free_object.WALL_FACE - reach, 0.0, 0.0])})
    assert float(at_wall["goal_distance"]) == pytest.approx(free_object.WALL_FACE - reach)
    assert float(at_wall["yaw_error"]) == pytest.approx(math.pi / 2)
    assert float(at_wall["at_wall"]) == 1.0
