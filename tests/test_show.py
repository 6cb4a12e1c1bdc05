"""Pictures of a scene: grids at the policy's size (upscaled) and at 256x256."""

import numpy as np
from PIL import Image

from envs.show import image_grid, write_pictures


def test_image_grid_tiles_row_by_row_with_gaps():
    images = np.stack([np.full((4, 4, 3), value, np.uint8) for value in (10, 20, 30)])
    grid = image_grid(images, columns=2, gap=1)
    assert grid.shape == (9, 9, 3)
    assert grid[0, 0, 0] == 10 and grid[0, 5, 0] == 20 and grid[5, 0, 0] == 30 and grid[8, 8, 0] == 255


def test_pictures_of_random_states_are_written(tmp_path):
    small, large = write_pictures("envs.render_check:dclaw_like", tmp_path, states=2, size=16)
    with Image.open(small) as a, Image.open(large) as b:
        assert a.size == b.size == (2 * 256 + 2, 256)


def test_task_pictures_show_random_states_goals_and_starts(tmp_path):
    from envs.show import write_task_pictures

    paths = write_task_pictures("valve", tmp_path, states=2, size=16)
    assert sorted(p.name for p in paths) == sorted(
        f"valve_{kind}_{size}px.png" for kind in ("random_states", "goal_examples", "eval_starts") for size in (16, 256)
    )
    with Image.open(tmp_path / "valve_eval_starts_256px.png") as grid:
        assert grid.size == (4 * 256 + 3 * 2, 2 * 256 + 2)  # eight starts, four a row
