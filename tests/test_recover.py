"""`python -m envs.recover`: starts against the walls, and the search's table from them."""

import json
import math

import numpy as np
import pytest

from envs import free_object, recover


@pytest.mark.parametrize("start", recover.STARTS)
def test_each_start_lies_the_gap_clear_of_its_walls(start):
    pose = recover.against_walls(*start)
    assert float(free_object.wall_clearance(pose)) == pytest.approx(recover.GAP, abs=1e-6)
    yaw, x_side, y_side = start
    for axis, side in enumerate((x_side, y_side)):
        # Centred along a free axis; against a wall, moving the object toward it closes the gap.
        if side == 0:
            assert pose[axis] == 0.0
        else:
            nearer = pose.copy()
            nearer[axis] += side * recover.GAP
            assert float(free_object.wall_clearance(nearer)) == pytest.approx(0.0, abs=1e-6)


def test_the_goals_yaw_in_a_corner_is_as_far_as_the_object_can_be_from_the_goal_at_that_yaw():
    corner = recover.against_walls(-math.pi / 2, 1, 1)
    # Its prongs at -90, 30 and 150 degrees: the one at 30 degrees meets the +x wall, the one at
    # 150 degrees reaches only sin(150 deg) = 1/2 toward the +y wall.
    reach = free_object.WALL_FACE - free_object.PRONG_RADIUS - recover.GAP
    expected = [reach - free_object.PRONG_TIP_RADIUS * math.cos(math.pi / 6), reach - free_object.PRONG_TIP_RADIUS / 2]
    np.testing.assert_allclose(corner[:2], expected, atol=1e-6)


def test_a_small_search_writes_a_row_a_start(tmp_path, capsys):
    out = tmp_path / "recover.json"
    recover.main(
        ["--steps", "4", "--knots", "2", "--population", "4", "--elites", "2", "--iterations", "2", "--out", str(out)]
    )
    rows = json.loads(out.read_text())["rows"]
    assert len(rows) == len(recover.STARTS) and capsys.readouterr().out.count("\n| [") == len(rows)
    for row, start in zip(rows, recover.STARTS):
        np.testing.assert_allclose(row["start"], recover.against_walls(*start), atol=1e-4)
        assert row["searched best measure"] <= row["random best measure"] <= row["random median measure"]
        assert 0 < row["start distance (m)"] < 0.12


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--elites", "20", "--population", "10"], "--elites (20) must be at most --population (10)"),
        (["--steps", "50", "--knots", "7"], "--steps (50) must be a multiple of --knots (7)"),
        (["--iterations", "0"], "must be >= 1"),
    ],
)
def test_bad_arguments_end_in_one_error(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        recover.parse_args(argv)
    assert exit_info.value.code == 2 and message in capsys.readouterr().err
