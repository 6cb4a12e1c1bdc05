"""Pixels inside XLA: a ray-cast renderer for MuJoCo scenes built from primitive geoms.

A pinhole camera placed like MuJoCo's free camera casts one ray per sub-pixel through the
scene's visible planes, spheres, capsules, ellipsoids and boxes; the nearest hit is shaded
with the geom's colour, a Lambert term from one fixed directional light and some ambient
light (planes optionally checkered); sub-pixels are box-filtered down to the output size.
R3L rendered at 128x128 and anti-aliased down to 32x32, hence the default 4x4 sub-pixels.

All rays of a pinhole camera share one origin, so each ray-geom test is a closed-form entry
distance written as per-geom terms (computed once per frame) and dot products of the ray
direction with them; all geoms of a type are tested at once, rays on the minor axis, and the
nearest hit is one reduction over geoms. Geoms welded to the world are cast once when the
renderer is built. The quadratics use a cancellation-free discriminant and the stable root,
so float32 distances stay within about 1e-7 m of MuJoCo's float64 ``mj_ray`` (typically;
grazing rays are as sensitive as the float32 rounding of the pose allows).

Which geoms are visible, and how planes are hit, follow ``mj_ray``: geoms with zero alpha (in
their rgba, or in their material's rgba when they have one) are skipped, a plane is hit only
from its front (+z) side and only within its size when the size is positive. Geom groups are
not consulted: every visible geom is drawn.
"""

from __future__ import annotations

import dataclasses
import functools
import operator
from collections.abc import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# Plain ints: comparing a jax array with a mujoco enum member gives a Python bool, not an array.
PLANE, SPHERE, CAPSULE, ELLIPSOID, BOX = (
    int(t)
    for t in (
        mujoco.mjtGeom.mjGEOM_PLANE,
        mujoco.mjtGeom.mjGEOM_SPHERE,
        mujoco.mjtGeom.mjGEOM_CAPSULE,
        mujoco.mjtGeom.mjGEOM_ELLIPSOID,
        mujoco.mjtGeom.mjGEOM_BOX,
    )
)
RENDERED_TYPES = (PLANE, SPHERE, CAPSULE, ELLIPSOID, BOX)

LIGHT_DIRECTION = (0.3, -0.4, 1.0)  # towards the light, world frame; normalized below
AMBIENT = 0.3
DIFFUSE = 0.7
BACKGROUND_RGB = (0.15, 0.16, 0.2)
CHECKER_CELL_M = 0.04
CHECKER_DARKENING = 0.75


@dataclasses.dataclass(frozen=True)
class Camera:
    """MuJoCo free camera (``mjvCamera`` of type free): it looks at ``lookat`` from
    ``distance`` metres, ``azimuth`` degrees about world z (0 looks along +x) and ``elevation``
    degrees (negative looks down); ``fovy`` is the vertical field of view in degrees."""

    lookat: tuple[float, float, float]
    distance: float
    azimuth: float
    elevation: float
    fovy: float = 45.0

    def frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Camera position and its forward, up and right unit vectors (world, float64).

        Same as ``mjv_updateCamera`` for a free camera, averaged over the two stereo eyes."""
        azimuth, elevation = np.deg2rad(self.azimuth), np.deg2rad(self.elevation)
        forward = np.array(
            [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
        )
        up = np.array([-np.sin(elevation) * np.cos(azimuth), -np.sin(elevation) * np.sin(azimuth), np.cos(elevation)])
        position = np.asarray(self.lookat, dtype=np.float64) - self.distance * forward
        return position, forward, up, np.cross(forward, up)


# The authors' free cameras per task (fovy 45, MuJoCo's default), from their variant specs.
def camera_rays(camera: Camera, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Origin (3,) and unit directions (resolution, resolution, 3) through pixel centres.

    Row 0 is the top of the image and column 0 its left, as in ``mujoco.Renderer`` images."""
    position, forward, up, right = camera.frame()
    half_extent = np.tan(np.deg2rad(camera.fovy) / 2)
    centres = (np.arange(resolution) + 0.5) / resolution * 2 - 1
    across = centres[None, :, None] * half_extent * right
    down = -centres[:, None, None] * half_extent * up
    directions = forward + across + down
    return position, directions / np.linalg.norm(directions, axis=-1, keepdims=True)


@dataclasses.dataclass(frozen=True)
class _Geoms:
    """The visible geoms of one type: ids into the model, sizes and rgb colours."""

    geom_type: int
    ids: np.ndarray
    size: np.ndarray
    rgb: np.ndarray


def _visible_geoms(mj_model: mujoco.MjModel) -> list[_Geoms]:
    """Visible geoms grouped by type, with ``mj_ray``'s visibility rule; raises on a visible
    geom of a type the renderer does not draw."""
    material_alpha = np.append(mj_model.mat_rgba[:, 3], 1.0)[mj_model.geom_matid]
    alpha = np.where(mj_model.geom_matid >= 0, material_alpha, mj_model.geom_rgba[:, 3])
    visible = alpha > 0
    unsupported = visible & ~np.isin(mj_model.geom_type, RENDERED_TYPES)
    if unsupported.any():
        names = [
            f"{mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_GEOM, i) or f'#{i}'}"
            f" ({mujoco.mjtGeom(mj_model.geom_type[i]).name})"
            for i in np.flatnonzero(unsupported)
        ]
        raise ValueError(
            "the renderer draws only planes, spheres, capsules, ellipsoids and boxes; "
            f"make these geoms invisible (rgba alpha 0) or change them: {', '.join(names)}"
        )
    groups = []
    for geom_type in RENDERED_TYPES:
        ids = np.flatnonzero(visible & (mj_model.geom_type == geom_type))
        if ids.size:
            groups.append(
                _Geoms(
                    geom_type,
                    ids,
                    mj_model.geom_size[ids].astype(np.float32),
                    mj_model.geom_rgba[ids, :3].astype(np.float32),
                )
            )
    if not groups:
        raise ValueError("the model has no visible geom to render")
    return groups


# Vectors are tuples of 2 or 3 broadcastable arrays (structure of arrays), never arrays with a
# trailing axis of 3: every vector operation is then elementwise, and XLA fuses a whole
# ray-geom test into one loop instead of a chain of tiny reductions, much faster on XLA:CPU
# (benchmarks/results/decisions_without_raw_output.md).
Vec = tuple


def _dot(a: Vec, b: Vec) -> jax.Array:
    return functools.reduce(operator.add, (x * y for x, y in zip(a, b, strict=True)))


def _scale(a: Vec, factors) -> Vec:
    return tuple(x * f for x, f in zip(a, factors, strict=True))


def _rows(rotation) -> tuple[Vec, Vec, Vec]:
    """The entries of rotations (..., 3, 3) as rows of a 3x3 nested tuple: ``rows[j][i] = R[..., j, i]``."""
    return tuple(tuple(rotation[..., j, i] for i in range(3)) for j in range(3))


def _into_frame(rows: tuple[Vec, Vec, Vec], vector: Vec) -> Vec:
    """``R^T x`` for a rotation given as rows (``_rows``) and a vector broadcastable against its entries."""
    return tuple(_dot([rows[j][i] for j in range(3)], vector) for i in range(3))


def _cross(a: Vec, b: Vec) -> Vec:
    return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]


def _ball_entry(a, b, cross_squared, c, radius_squared) -> jax.Array:
    """Near root of ``a t^2 + 2 b t + c = 0`` for a ray entering a ball from outside, inf on a
    miss. Stable in float32: the discriminant ``b^2 - a c`` is passed as ``a r^2 - |p x v|^2``
    (the ray's closest approach, no cancellation) and the near root is ``c / q``."""
    discriminant = a * radius_squared - cross_squared
    hit = (discriminant >= 0) & (c > 0) & (b < 0)
    return jnp.where(hit, c / (jnp.sqrt(jnp.maximum(discriminant, 0)) - b), jnp.inf)


# Entry distances into geoms of one type, inf on a miss: m is the camera minus each geom's centre
# (a Vec), rotation the geom frames (as ``_rows``), size their MuJoCo sizes (numpy, last axis 3),
# d the unit ray directions (a Vec); all in the world frame and broadcast against each other.
# The XLA caster tests k geoms at once (m of (k, 1), d of (1, r): rays on the minor axis, so that
# XLA vectorizes over them), the tile kernel one geom at a time (m scalars, d a tile of rays).
# Per-geom terms are written apart from per-ray ones, which are mostly dot products with d.
def _plane_entry(m, rotation, size, d):
    p, v = _into_frame(rotation, m), _into_frame(rotation, d)
    t = -p[2] / v[2]
    half_x, half_y = (np.where(size[..., i] > 0, size[..., i], np.inf) for i in range(2))
    within = (jnp.abs(p[0] + t * v[0]) <= half_x) & (jnp.abs(p[1] + t * v[1]) <= half_y)
    return jnp.where((v[2] < 0) & (p[2] > 0) & within, t, jnp.inf)


def _sphere_entry(m, rotation, size, d):
    radius_squared = size[..., 0] ** 2
    m_cross_d = _cross(m, d)
    return _ball_entry(1.0, _dot(m, d), _dot(m_cross_d, m_cross_d), _dot(m, m) - radius_squared, radius_squared)


def _ellipsoid_entry(m, rotation, size, d):
    """The ellipsoid frame scaled by 1/size holds a unit ball."""
    inverse_size = list(1 / np.moveaxis(size, -1, 0))
    p, v = _scale(_into_frame(rotation, m), inverse_size), _scale(_into_frame(rotation, d), inverse_size)
    p_cross_v = _cross(p, v)
    return _ball_entry(_dot(v, v), _dot(p, v), _dot(p_cross_v, p_cross_v), _dot(p, p) - 1, 1.0)


def _capsule_entry(m, rotation, size, d):
    """A capsule is a finite cylinder capped by two balls. The cylinder is solved in the plane
    across the axis u (w: the camera's offset from the axis line; the ray's closest approach to
    that line is (d . (u x w)) / |d across u|). Where the ray enters the infinite cylinder
    beyond an end, or starts inside it, only that end's ball can be hit first: one ball test."""
    radius_squared, half_length = size[..., 0] ** 2, size[..., 1]
    axis = tuple(rotation[i][2] for i in range(3))
    along = _dot(m, axis)
    offset = tuple(m_i - along * u_i for m_i, u_i in zip(m, axis, strict=True))
    d_along = _dot(d, axis)
    side = _ball_entry(
        1 - d_along * d_along,
        _dot(offset, d),
        _dot(_cross(axis, offset), d) ** 2,
        _dot(offset, offset) - radius_squared,
        radius_squared,
    )
    height = jnp.where(jnp.isfinite(side), along + side * d_along, along)
    end = jnp.where(height > 0, half_length, -half_length)
    to_end = tuple(m_i - end * u_i for m_i, u_i in zip(m, axis, strict=True))
    to_end_cross_d = _cross(to_end, d)
    cap = _ball_entry(
        1.0,
        _dot(to_end, d),
        _dot(to_end_cross_d, to_end_cross_d),
        _dot(to_end, to_end) - radius_squared,
        radius_squared,
    )
    return jnp.minimum(jnp.where(jnp.abs(height) <= half_length, side, jnp.inf), cap)


def _box_entry(m, rotation, size, d):
    enter, leave = -jnp.inf, jnp.inf
    halves = np.moveaxis(size, -1, 0)
    for p_i, v_i, half in zip(_into_frame(rotation, m), _into_frame(rotation, d), halves, strict=True):
        inverse = 1 / jnp.where(jnp.abs(v_i) < 1e-30, 1e-30, v_i)
        to_low, to_high = (-half - p_i) * inverse, (half - p_i) * inverse
        enter = jnp.maximum(enter, jnp.minimum(to_low, to_high))
        leave = jnp.minimum(leave, jnp.maximum(to_low, to_high))
    return jnp.where((enter <= leave) & (enter > 0), enter, jnp.inf)


def _normal_coefficients(geom_type: int, size: np.ndarray) -> np.ndarray:
    """(k, 9) constants of the outward normal, unnormalized, at a surface point q of the geom
    frame: ``(q - clip(q, -segment, segment)) * curvature + constant`` for every type but the
    box (whose normal is the axis of its largest scaled coordinate). For a ball, capsule or
    ellipsoid that is q minus the nearest point of its core segment, scaled by 1/size^2."""
    segment, curvature, constant = np.zeros_like(size), np.ones_like(size), np.zeros_like(size)
    if geom_type == CAPSULE:
        segment[:, 2] = size[:, 1]
    elif geom_type == ELLIPSOID:
        curvature = 1 / size**2
    elif geom_type == PLANE:
        curvature[:], constant[:, 2] = 0, 1
    return np.concatenate([segment, curvature, constant], -1)


def _box_normal(q, size):
    scaled = [jnp.abs(q_i) / size[..., i] for i, q_i in enumerate(q)]
    largest = jnp.maximum(scaled[0], jnp.maximum(scaled[1], scaled[2]))
    # On the face of the largest scaled coordinate q_i is not 0, so its sign is +-1.
    return tuple(jnp.where(s == largest, jnp.where(q_i < 0, -1.0, 1.0), 0.0) for s, q_i in zip(scaled, q, strict=True))


def _surface_normal(point: Vec, segment, curvature, constant) -> Vec:
    """The unnormalized outward normal at a geom-frame surface point of a non-box geom, from its
    ``_normal_coefficients`` (segment, curvature and constant, each a Vec)."""
    return tuple(
        (q - jnp.clip(q, -half, half)) * k + c
        for q, half, k, c in zip(point, segment, curvature, constant, strict=True)
    )


def _brightness(normal: Vec, light: Vec, point: Vec, checkered) -> jax.Array:
    """Ambient plus Lambert term at a surface point (geom frame: normal, light and point), darkened
    on every other floor cell where ``checkered`` (a bool or bool array) holds."""
    cosine = _dot(normal, light) * jax.lax.rsqrt(jnp.maximum(_dot(normal, normal), 1e-24))
    brightness = AMBIENT + DIFFUSE * jnp.maximum(cosine, 0)
    if checkered is False:
        return brightness
    cells = jnp.floor(point[0] / CHECKER_CELL_M) + jnp.floor(point[1] / CHECKER_CELL_M)
    dark = checkered & (cells - 2 * jnp.floor(cells / 2) == 1)
    return jnp.where(dark, CHECKER_DARKENING * brightness, brightness)


_ENTRY = {
    PLANE: _plane_entry,
    SPHERE: _sphere_entry,
    CAPSULE: _capsule_entry,
    ELLIPSOID: _ellipsoid_entry,
    BOX: _box_entry,
}


@dataclasses.dataclass(frozen=True)
class _Scene:
    """The visible geoms of one frame, one entry per group: world positions (k, 3), rotations
    (k, 3, 3), and the camera position in each geom's frame (a Vec of (k,))."""

    positions: list[jax.Array]
    rotations: list[jax.Array]
    cameras: list[Vec]


def _pose_scene(groups: list[_Geoms], geom_xpos, geom_xmat, origin: np.ndarray) -> _Scene:
    geom_xmat = jnp.reshape(geom_xmat, (-1, 3, 3))
    positions = [geom_xpos[g.ids] for g in groups]
    rotations = [geom_xmat[g.ids] for g in groups]
    cameras = [
        _into_frame(_rows(r), tuple(origin[i] - x[:, i] for i in range(3)))
        for x, r in zip(positions, rotations, strict=True)
    ]
    return _Scene(positions, rotations, cameras)


def _nearest_hits(groups: list[_Geoms], scene: _Scene, directions: np.ndarray, origin: np.ndarray):
    """Distance (r,) to the nearest visible surface along each unit direction (3, r), inf on a
    miss, and the index (r,) of the hit geom among all groups' geoms."""
    rays = tuple(d[None, :] for d in directions)
    distances = jnp.concatenate(
        [
            _ENTRY[g.geom_type](
                tuple(origin[i] - x[:, i, None] for i in range(3)), _rows(r[:, None]), g.size[:, None], rays
            )
            for g, x, r in zip(groups, scene.positions, scene.rotations, strict=True)
        ]
    )
    nearest = jnp.argmin(distances, axis=0)
    # XLA:CPU reads the minimum back faster than it takes a second min (see `Vec`'s measurements).
    if jax.default_backend() == "cpu":
        return jnp.take_along_axis(distances, nearest[None], axis=0)[0], nearest
    return jnp.min(distances, axis=0), nearest  # GPU: fused with the argmin into one pass


def _shade(groups: list[_Geoms], scene: _Scene, directions, distance, nearest, checker_floor: bool):
    """rgb (r, 3) of each ray's hit: geom colour x (ambient + Lambert), planes checkered.

    Works in the hit geom's frame (the light too), with each ray's geom data fetched by one
    gather from a per-frame table and one from a constant table."""
    rotations = jnp.concatenate(scene.rotations)
    cameras = jnp.stack([jnp.concatenate(c) for c in zip(*scene.cameras, strict=True)], -1)
    lights = jnp.stack(_into_frame(_rows(rotations), tuple(_light_direction())), -1)
    posed = jnp.concatenate([rotations.reshape(-1, 9), cameras, lights], -1)
    fixed = np.concatenate(
        [
            np.concatenate(
                [g.size, g.rgb, np.full((g.ids.size, 1), g.geom_type), _normal_coefficients(g.geom_type, g.size)], -1
            )
            for g in groups
        ]
    )
    # jnp.take, not indexing: XLA:CPU runs the batched gather that vmap makes of it faster (see `Vec`).
    posed, fixed = (jnp.take(table, nearest, axis=0, mode="clip") for table in (posed, jnp.asarray(fixed)))
    rotation, camera, local_light = posed[:, :9].reshape(-1, 3, 3), posed[:, 9:12].T, posed[:, 12:].T
    size, rgb, geom_type = fixed[:, :3], fixed[:, 3:6], fixed[:, 6]
    segment, curvature, constant = fixed[:, 7:10].T, fixed[:, 10:13].T, fixed[:, 13:16].T
    hit = jnp.isfinite(distance)
    travel = jnp.where(hit, distance, 0)
    local_directions = _into_frame(_rows(rotation), tuple(directions))
    point = tuple(c + travel * d for c, d in zip(camera, local_directions, strict=True))
    normal = _surface_normal(point, segment, curvature, constant)
    if any(g.geom_type == BOX for g in groups):
        box_normal = _box_normal(point, size)
        normal = tuple(jnp.where(geom_type == BOX, b, n) for b, n in zip(box_normal, normal, strict=True))
    brightness = _brightness(normal, tuple(local_light), point, checker_floor and geom_type == PLANE)
    return jnp.where(hit[:, None], rgb * brightness[:, None], np.asarray(BACKGROUND_RGB, np.float32))


def _light_direction() -> np.ndarray:
    return np.asarray(LIGHT_DIRECTION, np.float32) / np.linalg.norm(LIGHT_DIRECTION)


def _camera_arrays(camera: Camera, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Ray origin (3,) and unit directions (3, resolution^2), float32, rows first."""
    origin, directions = camera_rays(camera, resolution)
    return origin.astype(np.float32), directions.reshape(-1, 3).T.astype(np.float32)


def _subset(groups: list[_Geoms], keep: np.ndarray) -> list[_Geoms]:
    """The geoms of ``groups`` whose model id is marked in ``keep`` (ngeom,), empty groups dropped."""
    parts = [(g, keep[g.ids]) for g in groups]
    return [_Geoms(g.geom_type, g.ids[k], g.size[k], g.rgb[k]) for g, k in parts if k.any()]


def _cast_groups(
    groups: list[_Geoms], geom_xpos, geom_xmat, origin: np.ndarray, directions: np.ndarray, checker_floor: bool
):
    """Distance (r,), geom id (r,) and linear rgb (r, 3) of the nearest of ``groups`` along each ray."""
    if not groups:
        return (
            jnp.full(directions.shape[1], jnp.inf),
            jnp.full(directions.shape[1], -1, jnp.int32),
            jnp.broadcast_to(np.asarray(BACKGROUND_RGB, np.float32), (directions.shape[1], 3)),
        )
    scene = _pose_scene(groups, geom_xpos, geom_xmat, origin)
    distance, nearest = _nearest_hits(groups, scene, directions, origin)
    geom_ids = jnp.asarray(np.concatenate([g.ids for g in groups]), jnp.int32)
    geom_id = jnp.where(jnp.isfinite(distance), jnp.take(geom_ids, nearest, mode="clip"), -1)
    return distance, geom_id, _shade(groups, scene, directions, distance, nearest, checker_floor)


@dataclasses.dataclass(frozen=True)
class _Rays:
    """The ``resolution^2`` rays of a camera through a model, rows first: origin (3,) and unit
    directions (3, r); the visible geoms that move; and what the rays hit of the geoms welded to
    the world: distance (r,), geom id (r,) and linear rgb (r, 3), inf, -1 and the background on a miss."""

    origin: np.ndarray
    directions: np.ndarray
    moving: list[_Geoms]
    static_distance: np.ndarray
    static_id: np.ndarray
    static_rgb: np.ndarray


def _prepare_rays(mj_model: mujoco.MjModel, camera: Camera, resolution: int, checker_floor: bool) -> _Rays:
    """Geoms welded to the world never move: they are cast and shaded once, here, at the model's
    pose, so each frame tests moving geoms only."""
    groups = _visible_geoms(mj_model)
    origin, directions = _camera_arrays(camera, resolution)
    welded = mj_model.body_weldid[mj_model.geom_bodyid] == 0
    model_pose = mujoco.MjData(mj_model)
    mujoco.mj_kinematics(mj_model, model_pose)
    cast_static = functools.partial(
        _cast_groups, _subset(groups, welded), origin=origin, directions=directions, checker_floor=checker_floor
    )
    with jax.ensure_compile_time_eval():
        static_hits = [
            np.asarray(x)
            for x in jax.jit(cast_static)(
                model_pose.geom_xpos.astype(np.float32), model_pose.geom_xmat.astype(np.float32)
            )
        ]
    return _Rays(origin, directions, _subset(groups, ~welded), *static_hits)


def _make_caster(mj_model: mujoco.MjModel, camera: Camera, resolution: int, checker_floor: bool):
    """``cast(geom_xpos, geom_xmat) -> (distance (r,), geom id (r,), linear rgb (r, 3))`` for the
    ``resolution^2`` rays of ``camera``, rows first; misses give inf, -1 and the background.
    The entries of geoms welded to the world are not read (see ``_prepare_rays``)."""
    rays = _prepare_rays(mj_model, camera, resolution, checker_floor)

    def cast(geom_xpos: jax.Array, geom_xmat: jax.Array):
        distance, geom_id, rgb = _cast_groups(
            rays.moving, geom_xpos, geom_xmat, rays.origin, rays.directions, checker_floor
        )
        nearer = rays.static_distance < distance
        return (
            jnp.where(nearer, rays.static_distance, distance),
            jnp.where(nearer, rays.static_id, geom_id),
            jnp.where(nearer[:, None], rays.static_rgb, rgb),
        )

    return cast


def _quantize(rgb: jax.Array) -> jax.Array:
    return jnp.round(jnp.clip(rgb, 0, 1) * 255).astype(jnp.uint8)


RENDER_IMPLS = ("auto", "xla", "tiles")


def choose_renderer(impl: str, size: int, supersample: int, platform: str | None = None) -> str:
    """'auto' is 'tiles' on a GPU where its tile layout fits the image, else 'xla'. On an H100 at
    32x32, 4x4 rays per pixel and 4096 frames a call, the tiles gave 2.0 M frames/s against the
    XLA caster's 0.32 M, pixel for pixel the same images (`benchmarks/results/render_throughput_tiles_h100.json`)."""
    if impl not in RENDER_IMPLS:
        raise ValueError(f"unknown renderer impl {impl!r}; valid: {', '.join(RENDER_IMPLS)}")
    if impl != "auto":
        return impl
    from envs import render_tiles  # it builds on this module

    on_gpu = (platform or jax.default_backend()) == "gpu"
    return "tiles" if on_gpu and render_tiles.supports(size, supersample) else "xla"


def make_renderer(
    mj_model: mujoco.MjModel,
    camera: Camera,
    size: int = 32,
    supersample: int = 4,
    checker_floor: bool = True,
    impl: str = "auto",
) -> Callable[[jax.Array, jax.Array], jax.Array]:
    """Builds ``render(geom_xpos f32[ngeom, 3], geom_xmat f32[ngeom, 3, 3] or [ngeom, 9]) ->
    uint8[size, size, 3]``, a pure function (jit, vmap and scan it freely).

    Each output pixel averages ``supersample x supersample`` rays (a box filter), so the
    default renders 128x128 rays for a 32x32 image. ``impl``: 'xla', the caster of this module,
    on every backend; 'tiles', the same rays and shading as one GPU kernel over tiles of rays that
    skips the geoms outside each tile (``envs.render_tiles``; off a GPU it is interpreted, for
    tests); 'auto' (``choose_renderer``), the tiles on a GPU where they fit and the caster elsewhere."""
    if size < 1 or supersample < 1:
        raise ValueError(f"size and supersample must be positive, got {size} and {supersample}")
    if choose_renderer(impl, size, supersample) == "tiles":
        from envs import render_tiles  # it builds on this module

        return render_tiles.make_tiled_renderer(mj_model, camera, size, supersample, checker_floor)
    cast = _make_caster(mj_model, camera, size * supersample, checker_floor)

    def render(geom_xpos: jax.Array, geom_xmat: jax.Array) -> jax.Array:
        rgb = cast(geom_xpos, geom_xmat)[2].reshape(size, supersample, size, supersample, 3).mean(axis=(1, 3))
        return _quantize(rgb)

    return render


def make_depth_and_ids(
    mj_model: mujoco.MjModel, camera: Camera, size: int = 32
) -> Callable[[jax.Array, jax.Array], tuple[jax.Array, jax.Array]]:
    """Builds ``hits(geom_xpos, geom_xmat) -> (geom_id int32[size, size], distance f32[size, size])``
    for the ray through each pixel's centre (the rays of ``camera_rays(camera, size)``): the id of
    the nearest visible geom and the distance to it from the camera, -1 and inf on a miss. This is
    what ``mj_ray`` computes, for checking the renderer against MuJoCo."""
    cast = _make_caster(mj_model, camera, size, checker_floor=False)

    def hits(geom_xpos: jax.Array, geom_xmat: jax.Array) -> tuple[jax.Array, jax.Array]:
        distance, geom_id, _ = cast(geom_xpos, geom_xmat)
        return geom_id.reshape(size, size), distance.reshape(size, size)

    return hits
