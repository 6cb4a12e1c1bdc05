"""The tile kernel (interpreted off a GPU): the XLA caster's images, and a cull that skips only
geoms no ray of the tile hits."""

import jax
import mujoco
import numpy as np
import pytest

import envs
from envs import render, render_tiles
from envs.render_check import (
    DCLAW_LIKE_CAMERA,
    dclaw_like_scene,
    load_scene,
    random_geom_poses,
    random_qpos,
    tiles_agreement,
)


@pytest.fixture(scope="module")
def dclaw_like():
    mj_model = dclaw_like_scene()
    return mj_model, DCLAW_LIKE_CAMERA, random_geom_poses(mj_model, 3)


def _images(mj_model, camera, poses, size, supersample, impl):
    return np.asarray(jax.jit(jax.vmap(render.make_renderer(mj_model, camera, size, supersample, impl=impl)))(*poses))


@pytest.mark.parametrize(("size", "supersample"), [(16, 1), (16, 4)])
def test_tiles_render_the_xla_casters_images(dclaw_like, size, supersample):
    mj_model, camera, poses = dclaw_like
    tiles = _images(mj_model, camera, poses, size, supersample, "tiles")
    np.testing.assert_array_equal(tiles, _images(mj_model, camera, poses, size, supersample, "xla"))
    assert len(np.unique(tiles.reshape(-1, 3), axis=0)) > 10  # a scene, not a blank


@pytest.mark.parametrize("task", list(envs.TASKS))
def test_tiles_render_every_tasks_images(task):
    mj_model, camera = load_scene(task)
    report = tiles_agreement(mj_model, camera, lambda rng: random_qpos(rng, mj_model), 2, 16, 2)
    assert report["max_channel_difference"] == 0 and report["share_of_pixels_differing"] == 0
    assert 0 < report["geoms_tested_per_tile"] < report["moving_geoms"]


def test_a_scene_that_never_moves_is_its_pre_cast_image():
    mj_model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="sphere" size="0.2" rgba="1 0 0 1"/></worldbody></mujoco>'
    )
    camera = render.Camera(lookat=(0.0, 0.0, 0.0), distance=1.0, azimuth=90.0, elevation=-20.0)
    poses = random_geom_poses(mj_model, 1)
    tiles = _images(mj_model, camera, poses, 16, 4, "tiles")
    np.testing.assert_array_equal(tiles, _images(mj_model, camera, poses, 16, 4, "xla"))
    centre, corner = tiles[0, 8, 8].astype(int), tiles[0, 0, 0].astype(int)
    assert centre[0] > centre[1] + 50 and centre[0] > centre[2] + 50  # the red ball
    assert (corner != centre).any()


def test_the_cull_skips_most_geoms_and_no_geom_a_tile_hits():
    env = envs.load("valve")
    size, supersample = 32, 4
    scene = render_tiles.TiledScene(env.mj_model, env.task.camera, size, supersample, checker_floor=True)
    xpos, xmat = random_geom_poses(env.mj_model, 4)
    meets = np.asarray(jax.vmap(scene.frame_inputs)(xpos, xmat)[1])[..., : len(scene.geoms)]
    assert meets.mean() < 0.5
    cast = render._make_caster(env.mj_model, env.task.camera, size * supersample, checker_floor=True)
    hit_ids = render_tiles._to_tiles(np.asarray(jax.vmap(cast)(xpos, xmat)[1]), size, supersample)
    moving_ids = np.concatenate([g.ids for g in scene.moving])
    for g, geom_id in enumerate(moving_ids):
        hit_in_tile = (hit_ids == geom_id).any(axis=(-2, -1))
        assert not (hit_in_tile & (meets[..., g] == 0)).any(), f"geom {geom_id} culled from a tile it shows in"


def test_tiles_and_back_is_the_identity():
    size, supersample = 32, 4
    rows_first = np.arange((size * supersample) ** 2)
    tiled = render_tiles._to_tiles(rows_first, size, supersample)
    assert tiled.shape == (64, 16, 16)
    # a tile's first sub-pixel of each pixel, back in image order, is the image at one ray per pixel
    first = render_tiles._from_tiles(tiled[:, 0, :], size, supersample)
    np.testing.assert_array_equal(first, rows_first.reshape(size, supersample, size, supersample)[:, 0, :, 0])


def test_layouts_the_tiles_cannot_take_and_unknown_impls_are_refused(dclaw_like):
    mj_model, camera, _ = dclaw_like
    assert not render_tiles.supports(16, 3) and not render_tiles.supports(18, 4)
    with pytest.raises(ValueError, match="supersample"):
        render.make_renderer(mj_model, camera, 16, 3, impl="tiles")
    with pytest.raises(ValueError, match="impl"):
        render.make_renderer(mj_model, camera, 16, 2, impl="opengl")


def test_auto_picks_the_tiles_on_a_gpu_where_they_fit_and_the_caster_elsewhere():
    assert render.choose_renderer("auto", 32, 4, "gpu") == "tiles"
    assert render.choose_renderer("auto", 16, 3, "gpu") == "xla"
    assert render.choose_renderer("auto", 32, 4, "cpu") == "xla"
    assert render.choose_renderer("xla", 32, 4, "gpu") == "xla"
    with pytest.raises(ValueError, match="renderer"):
        envs.EnvConfig(renderer="opengl")
