"""The JAX ray-cast renderer: shapes, where geoms land in the image, and agreement with mj_ray."""

import jax
import mujoco
import numpy as np
import pytest

from envs.render import BACKGROUND_RGB, Camera, make_depth_and_ids, make_renderer
from envs.render_check import DCLAW_LIKE_CAMERA, dclaw_like_scene, mj_ray_agreement, random_qpos

FRONT_CAMERA = Camera(lookat=(0.0, 0.0, 0.0), distance=1.0, azimuth=90.0, elevation=-20.0)

# A red ball up-left, a green capsule (tilted) right, a blue box (rotated) low-centre, and an
# invisible box (alpha 0) right in front of the camera.
HAND_PLACED_XML = """
<mujoco>
  <compiler angle="radian"/>
  <worldbody>
    <geom name="ball" type="sphere" pos="-0.15 0 0.12" size="0.06" rgba="1 0 0 1"/>
    <geom name="capsule" type="capsule" pos="0.2 0 0.05" size="0.04 0.08" euler="0 0.4 0" rgba="0 1 0 1"/>
    <geom name="box" type="box" pos="0 0 -0.12" size="0.07 0.05 0.04" euler="0.2 0.1 0.6" rgba="0 0 1 1"/>
    <geom name="ghost" type="box" pos="0 -0.6 0.2" size="0.1 0.1 0.1" rgba="1 1 1 0"/>
  </worldbody>
</mujoco>"""


def _posed(mj_model, qpos=None):
    mj_data = mujoco.MjData(mj_model)
    if qpos is not None:
        mj_data.qpos[:] = qpos
    mujoco.mj_kinematics(mj_model, mj_data)
    return mj_data.geom_xpos.astype(np.float32), mj_data.geom_xmat.astype(np.float32)


def _project(camera: Camera, point, size: int) -> tuple[int, int]:
    """Row and column of the pixel that sees a world point."""
    position, forward, up, right = camera.frame()
    offset = np.asarray(point) - position
    half_extent = np.tan(np.deg2rad(camera.fovy) / 2)
    x, y = (offset @ right, offset @ up) / (offset @ forward) / half_extent
    return int((1 - y) / 2 * size), int((x + 1) / 2 * size)


@pytest.fixture(scope="module")
def hand_placed():
    mj_model = mujoco.MjModel.from_xml_string(HAND_PLACED_XML)
    return mj_model, _posed(mj_model)


@pytest.mark.parametrize("size", [16, 32, 64])
def test_image_shape_and_dtype(hand_placed, size):
    mj_model, (geom_xpos, geom_xmat) = hand_placed
    image = jax.jit(make_renderer(mj_model, FRONT_CAMERA, size=size, supersample=2))(geom_xpos, geom_xmat)
    assert image.shape == (size, size, 3) and image.dtype == np.uint8


def test_geoms_render_where_geometry_says(hand_placed):
    mj_model, (geom_xpos, geom_xmat) = hand_placed
    size = 32
    image = np.asarray(jax.jit(make_renderer(mj_model, FRONT_CAMERA, size=size))(geom_xpos, geom_xmat))
    for name, channel in [("ball", 0), ("capsule", 1), ("box", 2)]:
        geom_id = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, name)
        pixel = image[_project(FRONT_CAMERA, geom_xpos[geom_id], size)].astype(int)
        assert pixel[channel] > 60 and np.delete(pixel, channel).max() == 0, (name, pixel)
    background = np.round(np.asarray(BACKGROUND_RGB) * 255)
    assert np.array_equal(image[0, 0], background) and np.array_equal(image[-1, -1], background)


def test_zero_alpha_geoms_are_invisible(hand_placed):
    mj_model, (geom_xpos, geom_xmat) = hand_placed
    opaque_ghost = mujoco.MjModel.from_xml_string(HAND_PLACED_XML.replace('rgba="1 1 1 0"', 'rgba="1 1 1 1"'))
    ghost_id = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, "ghost")
    geom_id, _ = make_depth_and_ids(opaque_ghost, FRONT_CAMERA, size=16)(geom_xpos, geom_xmat)
    assert (np.asarray(geom_id) == ghost_id).sum() > 10  # once visible, it covers part of the image
    geom_id, _ = make_depth_and_ids(mj_model, FRONT_CAMERA, size=16)(geom_xpos, geom_xmat)
    assert not (np.asarray(geom_id) == ghost_id).any()


def test_vmap_and_flat_rotations_match_single_frames():
    mj_model = dclaw_like_scene()
    rng = np.random.default_rng(1)
    poses = [_posed(mj_model, random_qpos(rng, mj_model)) for _ in range(2)]
    render = make_renderer(mj_model, DCLAW_LIKE_CAMERA, size=16, supersample=2)
    geom_xpos, geom_xmat = (np.stack(x) for x in zip(*poses, strict=True))
    batch = jax.jit(jax.vmap(render))(geom_xpos, geom_xmat.reshape(2, -1, 9))
    singles = [jax.jit(render)(*pose) for pose in poses]
    np.testing.assert_array_equal(batch, np.stack(singles))
    assert not np.array_equal(singles[0], singles[1])


def test_camera_frames_what_mujoco_free_camera_frames():
    mj_model = dclaw_like_scene()
    mj_data = mujoco.MjData(mj_model)
    mujoco.mj_forward(mj_model, mj_data)
    free_camera = mujoco.MjvCamera()
    free_camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    free_camera.lookat[:] = DCLAW_LIKE_CAMERA.lookat
    free_camera.distance = DCLAW_LIKE_CAMERA.distance
    free_camera.azimuth, free_camera.elevation = DCLAW_LIKE_CAMERA.azimuth, DCLAW_LIKE_CAMERA.elevation
    scene = mujoco.MjvScene(mj_model, maxgeom=100)
    mujoco.mjv_updateScene(mj_model, mj_data, mujoco.MjvOption(), None, free_camera, mujoco.mjtCatBit.mjCAT_ALL, scene)
    eyes = scene.camera
    position, forward, up, _ = DCLAW_LIKE_CAMERA.frame()
    np.testing.assert_allclose(position, (np.array(eyes[0].pos) + np.array(eyes[1].pos)) / 2, atol=1e-6)
    np.testing.assert_allclose(forward, eyes[0].forward, atol=1e-6)
    np.testing.assert_allclose(up, eyes[0].up, atol=1e-6)
    assert mj_model.vis.global_.fovy == DCLAW_LIKE_CAMERA.fovy


def test_central_rays_agree_with_mj_ray_on_a_sample():
    mj_model = dclaw_like_scene()
    report = mj_ray_agreement(mj_model, DCLAW_LIKE_CAMERA, lambda rng: random_qpos(rng, mj_model), n_states=8, size=16)
    assert report["id_agreement"] >= 0.995, report
    assert report["distance_max_abs_error_m"] <= 1e-5, report


def test_depth_and_ids_report_misses():
    mj_model = mujoco.MjModel.from_xml_string(HAND_PLACED_XML)
    geom_id, distance = make_depth_and_ids(mj_model, FRONT_CAMERA, size=8)(*_posed(mj_model))
    assert geom_id[0, 0] == -1 and np.isinf(distance[0, 0])


def test_visible_geom_of_unsupported_type_is_refused_by_name():
    mj_model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom name="can" type="cylinder" size="0.1 0.1"/></worldbody></mujoco>'
    )
    with pytest.raises(ValueError, match="can"):
        make_renderer(mj_model, FRONT_CAMERA)


def test_throughput_benchmark_runs_a_tiny_table():
    from benchmarks.render_throughput import run, table

    report = run(
        "envs.render_check:dclaw_like",
        batches=(2,),
        sizes=(8,),
        supersamples=(1,),
        max_rays_per_chunk=64,
        min_seconds=0.0,
        with_opengl=False,
    )
    assert {r["method"] for r in report["rows"]} == {"jax_raycast", "mjx_ray"}
    assert "| 8 | 1 | 2 |" in table(report)
