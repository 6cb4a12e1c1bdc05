"""Checks the JAX renderer against MuJoCo C's ``mj_multiRay``, pixel by pixel.

``mj_ray_agreement(mj_model, camera, sample_qpos)`` works on any primitive-geom model; this
module also holds a D'Claw-like primitive scene (three 3-link capsule fingers with fingertip
balls, a free three-prong object, arena walls, a rotated box and ellipsoid, an invisible
collision box and a floor plane) used by the tests and the throughput benchmark.

    python -m envs.render_check --states 100 --size 32 [--scene MODULE:FUNCTION]
    python -m envs.render_check --scene valve --tiles 4   # the tile kernel against the XLA caster
"""

from __future__ import annotations

import argparse
import importlib
import json
from collections.abc import Callable

import jax
import mujoco
import numpy as np

from envs.render import Camera, camera_rays, make_depth_and_ids, make_renderer

DCLAW_LIKE_CAMERA = Camera(lookat=(0.04, 0.008, 0.026), distance=0.38, azimuth=180.0, elevation=-36.0)

_FINGER = """
<body name="finger{i}" pos="{x:.4f} {y:.4f} 0.25" euler="0 0 {yaw:.4f}">
  <joint name="f{i}_base" axis="1 0 0" range="-0.45 0.45"/>
  <geom type="capsule" fromto="0 0 0 0 0 -0.055" size="0.012" rgba="0.75 0.75 0.78 1"/>
  <body pos="0 0 -0.055">
    <joint name="f{i}_mid" axis="0 1 0" range="-0.9 0.9"/>
    <geom type="capsule" fromto="0 0 0 0 0 -0.065" size="0.011" rgba="0.25 0.3 0.8 1"/>
    <body pos="0 0 -0.065">
      <joint name="f{i}_tip" axis="0 1 0" range="-0.9 0.9"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.055" size="0.01" rgba="0.75 0.75 0.78 1"/>
      <geom type="sphere" pos="0 0 -0.06" size="0.012" rgba="0.9 0.5 0.1 1"/>
    </body>
  </body>
</body>"""

_WALL = '<geom type="box" pos="{x} {y} 0.04" size="{sx} {sy} 0.04" rgba="0.55 0.4 0.25 1"/>'


def dclaw_like_scene() -> mujoco.MjModel:
    """A D'Claw-like model of 24 primitive geoms (one of them invisible); its qpos is 9 finger
    hinges then the object's free joint."""
    fingers = "".join(
        _FINGER.format(i=i, x=0.05 * np.cos(yaw), y=0.05 * np.sin(yaw), yaw=yaw)
        for i, yaw in enumerate(np.deg2rad([0.0, 120.0, 240.0]))
    )
    walls = "".join(
        _WALL.format(x=x, y=y, sx=sx, sy=sy)
        for x, y, sx, sy in [
            (0.15, 0, 0.005, 0.155),
            (-0.15, 0, 0.005, 0.155),
            (0, 0.15, 0.155, 0.005),
            (0, -0.15, 0.155, 0.005),
        ]
    )
    prong_colours = ["0.9 0.15 0.1 1", "0.1 0.8 0.2 1", "0.15 0.3 0.9 1"]
    prongs = "".join(
        f'<geom type="capsule" size="0.015 0.03" pos="{0.035 * np.cos(a):.4f} {0.035 * np.sin(a):.4f} 0"'
        f' euler="{np.pi / 2:.4f} 0 {a + np.pi / 2:.4f}" rgba="{rgba}"/>'
        for a, rgba in zip(np.deg2rad([0.0, 120.0, 240.0]), prong_colours, strict=True)
    )
    xml = f"""
<mujoco model="dclaw_like_primitives">
  <compiler angle="radian"/>
  <worldbody>
    <light directional="true" pos="0 0 1" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="0 0 0.05" rgba="0.85 0.85 0.8 1"/>
    <geom name="mount" type="box" pos="0 0 0.27" size="0.075 0.075 0.012" euler="0 0 0.5"
          rgba="0.2 0.2 0.2 1"/>
    <geom name="ramp" type="box" pos="-0.09 0.09 0.02" size="0.03 0.02 0.01" euler="0.3 0.4 0.8"
          rgba="0.6 0.6 0.1 1"/>
    <geom name="egg" type="ellipsoid" pos="-0.09 -0.09 0.03" size="0.03 0.015 0.02" euler="0.5 0 1"
          rgba="0.7 0.2 0.7 1"/>
    {walls}{fingers}
    <body name="object" pos="0 0 0.03">
      <freejoint/>
      <geom name="hub" type="ellipsoid" size="0.02 0.02 0.012" rgba="0.3 0.3 0.3 1"/>
      {prongs}
      <geom name="object_collision" type="box" size="0.06 0.06 0.02" rgba="1 1 1 0"/>
    </body>
  </worldbody>
</mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


def dclaw_like() -> tuple[mujoco.MjModel, Camera]:
    """The D'Claw-like scene and its camera: the default ``--scene`` here and in the benchmark."""
    return dclaw_like_scene(), DCLAW_LIKE_CAMERA


def random_qpos(rng: np.random.Generator, mj_model: mujoco.MjModel) -> np.ndarray:
    """A random configuration of any model: limited hinges and slides uniform in their range,
    unlimited ones near qpos0, free bodies moved a few centimetres (up) and turned anyhow."""
    qpos = mj_model.qpos0.copy()
    for joint in range(mj_model.njnt):
        start, kind = mj_model.jnt_qposadr[joint], mujoco.mjtJoint(mj_model.jnt_type[joint])
        if kind in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
            low, high = mj_model.jnt_range[joint]
            limited = mj_model.jnt_limited[joint] and low < high
            qpos[start] = rng.uniform(low, high) if limited else qpos[start] + rng.normal(scale=0.5)
        else:
            if kind == mujoco.mjtJoint.mjJNT_FREE:  # up, not down: above a floor, it stays in sight
                qpos[start : start + 3] += (*rng.normal(scale=0.05, size=2), rng.uniform(0, 0.08))
                start += 3
            quaternion = rng.normal(size=4)
            qpos[start : start + 4] = quaternion / np.linalg.norm(quaternion)
    return qpos


def load_scene(spec: str) -> tuple[mujoco.MjModel, Camera]:
    """A task name (``valve``, ``beads``, ``free_object``) -> its model and camera; or
    ``MODULE:FUNCTION`` -> what that function returns: ``(MjModel, Camera)``."""
    import envs

    if spec in envs.TASKS:
        env = envs.load(spec, physics="c", image_size=None)
        return env.mj_model, env.task.camera
    module, _, function = spec.partition(":")
    return getattr(importlib.import_module(module), function)()


# Below this |cos| between ray and surface normal, a hit distance moves by more than 3e-6 m when
# a float32-rounded pose shifts the surface by 3e-8 m: such grazing rays are reported apart.
GRAZING_COSINE = 0.01


def _mj_multiray(mj_model, mj_data, origin, directions):
    """Hit geom ids, distances and |cos incidence| of rays from one origin, with MuJoCo C."""
    geom_id = np.zeros(len(directions), np.int32)
    distance = np.zeros(len(directions))
    normal = np.zeros(directions.size)
    mujoco.mj_multiRay(
        mj_model,
        mj_data,
        origin,
        directions.ravel(),
        None,
        True,
        -1,
        geom_id,
        distance,
        normal,
        len(directions),
        mujoco.mjMAXVAL,
    )
    return geom_id, distance, np.abs(np.sum(normal.reshape(-1, 3) * directions, axis=-1))


def random_geom_poses(
    mj_model: mujoco.MjModel,
    n_states: int,
    seed: int = 0,
    sample_qpos: Callable[[np.random.Generator], np.ndarray] | None = None,
    visit: Callable[[mujoco.MjData], None] = lambda mj_data: None,
) -> tuple[np.ndarray, np.ndarray]:
    """float32 (geom_xpos [n, ngeom, 3], geom_xmat [n, ngeom, 3, 3]) of ``n_states`` states drawn by
    ``sample_qpos`` (default ``random_qpos``), by MuJoCo C's kinematics; ``visit`` sees each
    state's MjData."""
    sample_qpos = sample_qpos or (lambda rng: random_qpos(rng, mj_model))
    mj_data = mujoco.MjData(mj_model)
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(n_states):
        mj_data.qpos[:] = sample_qpos(rng)
        mujoco.mj_kinematics(mj_model, mj_data)
        poses.append((mj_data.geom_xpos.astype(np.float32), mj_data.geom_xmat.reshape(-1, 3, 3).astype(np.float32)))
        visit(mj_data)
    return tuple(np.stack(x) for x in zip(*poses, strict=True))


def tiles_agreement(
    mj_model: mujoco.MjModel,
    camera: Camera,
    sample_qpos: Callable[[np.random.Generator], np.ndarray],
    n_states: int = 100,
    size: int = 32,
    supersample: int = 4,
    seed: int = 0,
) -> dict:
    """Renders ``n_states`` random states with the tile kernel and with the XLA caster (on the
    default device: the kernel compiled where there is a GPU, interpreted elsewhere) and compares
    the images: the largest difference of a channel, the share of pixels that differ at all, and
    how many moving geoms a tile tested after the cone cull."""
    from envs import render_tiles

    geom_xpos, geom_xmat = random_geom_poses(mj_model, n_states, seed, sample_qpos)
    xla = jax.jit(jax.vmap(make_renderer(mj_model, camera, size, supersample, impl="xla")))(geom_xpos, geom_xmat)
    scene = render_tiles.TiledScene(mj_model, camera, size, supersample, checker_floor=True)
    tiles = jax.jit(jax.vmap(scene.render))(geom_xpos, geom_xmat)
    tested = np.asarray(jax.jit(jax.vmap(scene.frame_inputs))(geom_xpos, geom_xmat)[1])
    difference = np.abs(np.asarray(xla, np.int32) - np.asarray(tiles, np.int32))
    return {
        "states": n_states,
        "size": size,
        "supersample": supersample,
        "device": str(jax.devices()[0].device_kind),
        "max_channel_difference": int(difference.max()),
        "share_of_pixels_differing": float((difference.max(axis=-1) > 0).mean()),
        "moving_geoms": len(scene.geoms),
        "geoms_tested_per_tile": float(tested.sum(-1).mean()),
    }


def mj_ray_agreement(
    mj_model: mujoco.MjModel,
    camera: Camera,
    sample_qpos: Callable[[np.random.Generator], np.ndarray],
    n_states: int = 100,
    size: int = 32,
    seed: int = 0,
) -> dict:
    """Casts each pixel's central ray in ``n_states`` random states, with ``mj_multiRay``
    (float64, all geom groups, static geoms included, no body excluded) and with our renderer's
    ``make_depth_and_ids``, and compares the hit geoms and distances.

    Returns the fraction of pixels whose hit geom (or miss) agrees and, over pixels where both
    hit the same geom, the largest and 99th-percentile distance difference in metres, apart
    for grazing rays (|cos incidence| < ``GRAZING_COSINE``, where float32 rounding of the
    input pose alone can move the hit by more than 1e-5 m)."""
    origin, directions = camera_rays(camera, size)
    directions = directions.reshape(-1, 3)
    references = []
    geom_xpos, geom_xmat = random_geom_poses(
        mj_model,
        n_states,
        seed,
        sample_qpos,
        lambda data: references.append(_mj_multiray(mj_model, data, origin, directions)),
    )
    reference_ids, reference_distances, cosines = (np.stack(x) for x in zip(*references, strict=True))
    hits = jax.jit(jax.vmap(make_depth_and_ids(mj_model, camera, size)))
    ids, distances = (np.asarray(x).reshape(n_states, -1) for x in hits(geom_xpos, geom_xmat))
    same = ids == reference_ids
    both_hit = same & (ids >= 0)
    errors = np.abs(distances - reference_distances)
    grazing = both_hit & (cosines < GRAZING_COSINE)
    square = both_hit & ~grazing
    return {
        "states": n_states,
        "pixels": int(same.size),
        "id_agreement": float(same.mean()),
        "pixels_hit_same_geom": float(both_hit.mean()),
        "distance_max_abs_error_m": float(errors[square].max(initial=0.0)),
        "distance_p99_abs_error_m": float(np.percentile(errors[square], 99)) if square.any() else 0.0,
        "grazing_pixels": int(grazing.sum()),
        "grazing_distance_max_abs_error_m": float(errors[grazing].max(initial=0.0)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--scene",
        default="envs.render_check:dclaw_like",
        help="a task name, or MODULE:FUNCTION returning (MjModel, Camera)",
    )
    parser.add_argument("--states", type=int, default=100)
    parser.add_argument("--size", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--tiles",
        type=int,
        metavar="SUPERSAMPLE",
        help="instead: the tile kernel against the XLA caster at this many rays per pixel side",
    )
    args = parser.parse_args()
    mj_model, camera = load_scene(args.scene)
    sample = lambda rng: random_qpos(rng, mj_model)  # noqa: E731
    if args.tiles:
        report = tiles_agreement(mj_model, camera, sample, args.states, args.size, args.tiles, args.seed)
    else:
        report = mj_ray_agreement(mj_model, camera, sample, args.states, args.size, args.seed)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
