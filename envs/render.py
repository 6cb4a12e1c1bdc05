"""Pixels inside XLA: a ray-cast renderer for MuJoCo scenes built from primitive geoms.

A pinhole camera placed like MuJoCo's free camera casts one ray per sub-pixel through the
scene's visible planes, spheres, capsules, ellipsoids and boxes; the nearest hit is shaded
with the geom's colour, a Lambert term from one fixed directional light and some ambient
light (planes optionally checkered); sub-pixels are box-filtered down to the output size.
R3L rendered at 128x128 and anti-aliased down to 32x32, hence the default 4x4 sub-pixels.

All rays of a pinhole camera share one origin, so every ray-geom test is done in the geom's
own frame from one camera position per geom; each test is a closed-form entry distance, all
geoms of a type are tested at once and the nearest hit is one reduction over geoms. The
quadratics use the stable root (no cancellation between -b and the square root), which keeps
float32 distances within about 1e-7 m of MuJoCo's float64 ``mj_ray``.

Which geoms are visible, and how planes are hit, follow ``mj_ray``: geoms with zero alpha (in
their rgba, or in their material's rgba when they have one) are skipped, a plane is hit only
from its front (+z) side and only within its size when the size is positive.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# Plain ints: comparing a jax array with a mujoco enum member gives a Python bool, not an array.
PLANE, SPHERE, CAPSULE, ELLIPSOID, BOX = (int(t) for t in (
    mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE,
    mujoco.mjtGeom.mjGEOM_ELLIPSOID, mujoco.mjtGeom.mjGEOM_BOX))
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
        forward = np.array([np.cos(elevation) * np.cos(azimuth),
                            np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
        up = np.array([-np.sin(elevation) * np.cos(azimuth),
                       -np.sin(elevation) * np.sin(azimuth), np.cos(elevation)])
        position = np.asarray(self.lookat, dtype=np.float64) - self.distance * forward
        return position, forward, up, np.cross(forward, up)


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
    """The visible geoms of one type: ids into the model, sizes and linear rgb colours."""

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
        names = [f"{mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_GEOM, i) or f'#{i}'}"
                 f" ({mujoco.mjtGeom(mj_model.geom_type[i]).name})" for i in np.flatnonzero(unsupported)]
        raise ValueError("the renderer draws only planes, spheres, capsules, ellipsoids and boxes; "
                         f"make these geoms invisible (rgba alpha 0) or change them: {', '.join(names)}")
    groups = []
    for geom_type in RENDERED_TYPES:
        ids = np.flatnonzero(visible & (mj_model.geom_type == geom_type))
        if ids.size:
            groups.append(_Geoms(geom_type, ids, mj_model.geom_size[ids].astype(np.float32),
                                 mj_model.geom_rgba[ids, :3].astype(np.float32)))
    if not groups:
        raise ValueError("the model has no visible geom to render")
    return groups


def _unit_sphere_entry(p: jax.Array, v: jax.Array) -> jax.Array:
    """Entry distance of rays ``p + t v`` into the unit ball (last axis: 2 or 3 dims), inf on a
    miss or from inside. Stable in float32: the discriminant is taken from the ray's closest
    approach to the centre, and the near root as c / q (no cancellation)."""
    a = jnp.maximum(jnp.sum(v * v, axis=-1), 1e-30)
    b = jnp.sum(p * v, axis=-1)
    c = jnp.sum(p * p, axis=-1) - 1
    closest = p - (b / a)[..., None] * v
    discriminant_over_a = 1 - jnp.sum(closest * closest, axis=-1)
    q = jnp.sqrt(a * jnp.maximum(discriminant_over_a, 0)) - b
    hit = (discriminant_over_a >= 0) & (c > 0) & (b < 0)
    return jnp.where(hit, c / q, jnp.inf)


def _plane_entry(p, v, size):
    t = -p[..., 2] / v[..., 2]
    on_plane = p[..., :2] + t[..., None] * v[..., :2]
    within = jnp.all((size[:, :2] <= 0) | (jnp.abs(on_plane) <= size[:, :2]), axis=-1)
    hit = (v[..., 2] < 0) & (p[..., 2] > 0) & within
    return jnp.where(hit, t, jnp.inf)


def _sphere_entry(p, v, size):
    radius = size[:, :1]
    return _unit_sphere_entry(p / radius, v / radius)


def _ellipsoid_entry(p, v, size):
    return _unit_sphere_entry(p / size, v / size)


def _capsule_entry(p, v, size):
    """A capsule is the union of a finite cylinder and two end balls; for convex pieces seen
    from outside, the union's entry is the nearest of the pieces' entries."""
    radius, half_length = size[:, :1], size[:, 1]
    side = _unit_sphere_entry(p[..., :2] / radius, v[..., :2] / radius)
    side = jnp.where(jnp.abs(p[..., 2] + side * v[..., 2]) <= half_length, side, jnp.inf)
    end = np.zeros_like(size)
    end[:, 2] = half_length
    ends = jnp.minimum(_unit_sphere_entry((p - end) / radius, v / radius),
                       _unit_sphere_entry((p + end) / radius, v / radius))
    return jnp.minimum(side, ends)


def _box_entry(p, v, size):
    safe_v = jnp.where(jnp.abs(v) < 1e-30, 1e-30, v)
    to_low, to_high = (-size - p) / safe_v, (size - p) / safe_v
    enter = jnp.max(jnp.minimum(to_low, to_high), axis=-1)
    leave = jnp.min(jnp.maximum(to_low, to_high), axis=-1)
    return jnp.where((enter <= leave) & (enter > 0), enter, jnp.inf)


def _plane_normal(q, size):
    return jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], q.dtype), q.shape)


def _sphere_normal(q, size):
    return q


def _ellipsoid_normal(q, size):
    return q / (size * size)


def _capsule_normal(q, size):
    return q.at[..., 2].add(-jnp.clip(q[..., 2], -size[..., 1], size[..., 1]))


def _box_normal(q, size):
    scaled = jnp.abs(q) / size
    face = scaled == jnp.max(scaled, axis=-1, keepdims=True)
    return jnp.where(face, jnp.sign(q), 0.0)


# Per type: entry distance(p, v, size) of rays p + t v in the geom frame, and the outward
# (unnormalized) normal at a surface point q of the geom frame.
_ENTRY = {PLANE: _plane_entry, SPHERE: _sphere_entry, CAPSULE: _capsule_entry,
          ELLIPSOID: _ellipsoid_entry, BOX: _box_entry}
_NORMAL = {PLANE: _plane_normal, SPHERE: _sphere_normal, CAPSULE: _capsule_normal,
           ELLIPSOID: _ellipsoid_normal, BOX: _box_normal}


def _into_frame(rotation: jax.Array, vector: jax.Array) -> jax.Array:
    """``R^T x``, broadcasting rotations (..., 3, 3) against vectors (..., 3).

    A broadcast product and sum rather than a matmul: it stays float32 on GPUs (whose default
    matmul precision is TF32) and fuses into the ray-geom tests."""
    return jnp.sum(rotation * vector[..., :, None], axis=-2)


def _out_of_frame(rotation: jax.Array, vector: jax.Array) -> jax.Array:
    """``R x``, broadcasting like ``_into_frame``."""
    return jnp.sum(rotation * vector[..., None, :], axis=-1)


@dataclasses.dataclass(frozen=True)
class _Scene:
    """The visible geoms of one frame, in group order: rotations (k, 3, 3) and the camera
    position in each geom's frame (k, 3), one entry per group."""

    rotations: list[jax.Array]
    cameras: list[jax.Array]


def _pose_scene(groups: list[_Geoms], geom_xpos, geom_xmat, origin) -> _Scene:
    geom_xmat = jnp.reshape(geom_xmat, (-1, 3, 3))
    rotations = [geom_xmat[g.ids] for g in groups]
    cameras = [_into_frame(r, origin - geom_xpos[g.ids]) for g, r in zip(groups, rotations, strict=True)]
    return _Scene(rotations, cameras)


def _nearest_hits(groups: list[_Geoms], scene: _Scene, directions: jax.Array):
    """Distance (r,) to the nearest visible surface along each unit direction (r, 3), inf on a
    miss, and the index (r,) of the hit geom among all groups' geoms."""
    distances = jnp.concatenate(
        [_ENTRY[g.geom_type](p, _into_frame(r, directions[:, None, :]), g.size)
         for g, r, p in zip(groups, scene.rotations, scene.cameras, strict=True)], axis=-1)
    nearest = jnp.argmin(distances, axis=-1)
    return jnp.take_along_axis(distances, nearest[:, None], axis=-1)[:, 0], nearest


def _shade(groups: list[_Geoms], scene: _Scene, directions, distance, nearest, checker_floor: bool):
    """Linear rgb (r, 3) of each ray's hit: geom colour x (ambient + Lambert), planes checkered."""
    rotation = jnp.concatenate(scene.rotations)[nearest]
    camera = jnp.concatenate(scene.cameras)[nearest]
    size = jnp.asarray(np.concatenate([g.size for g in groups]))[nearest]
    rgb = jnp.asarray(np.concatenate([g.rgb for g in groups]))[nearest]
    geom_type = jnp.asarray(np.concatenate([np.full(g.ids.size, g.geom_type) for g in groups]))[nearest]
    hit = jnp.isfinite(distance)
    point = camera + jnp.where(hit, distance, 0)[:, None] * _into_frame(rotation, directions)
    normal = jnp.select([geom_type[:, None] == g.geom_type for g in groups],
                        [_NORMAL[g.geom_type](point, size) for g in groups])
    normal = _out_of_frame(rotation, normal)
    normal = normal / jnp.maximum(jnp.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
    light = np.asarray(LIGHT_DIRECTION, np.float32) / np.linalg.norm(LIGHT_DIRECTION)
    brightness = AMBIENT + DIFFUSE * jnp.maximum(jnp.sum(normal * light, axis=-1), 0)
    if checker_floor:
        cell = jnp.floor(point[:, :2] / CHECKER_CELL_M).astype(jnp.int32)
        dark = (geom_type == PLANE) & ((cell[:, 0] + cell[:, 1]) % 2 == 1)
        brightness = jnp.where(dark, CHECKER_DARKENING * brightness, brightness)
    return jnp.where(hit[:, None], rgb * brightness[:, None], np.asarray(BACKGROUND_RGB, np.float32))


def _camera_arrays(camera: Camera, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    origin, directions = camera_rays(camera, resolution)
    return origin.astype(np.float32), directions.reshape(-1, 3).astype(np.float32)


def make_renderer(mj_model: mujoco.MjModel, camera: Camera, size: int = 32, supersample: int = 4,
                  checker_floor: bool = True) -> Callable[[jax.Array, jax.Array], jax.Array]:
    """Builds ``render(geom_xpos f32[ngeom, 3], geom_xmat f32[ngeom, 3, 3] or [ngeom, 9]) ->
    uint8[size, size, 3]``, a pure function (jit, vmap and scan it freely).

    Each output pixel averages ``supersample x supersample`` rays (a box filter), so the
    default renders 128x128 rays for a 32x32 image."""
    if size < 1 or supersample < 1:
        raise ValueError(f"size and supersample must be positive, got {size} and {supersample}")
    groups = _visible_geoms(mj_model)
    origin, directions = _camera_arrays(camera, size * supersample)

    def render(geom_xpos: jax.Array, geom_xmat: jax.Array) -> jax.Array:
        scene = _pose_scene(groups, geom_xpos, geom_xmat, origin)
        distance, nearest = _nearest_hits(groups, scene, directions)
        rgb = _shade(groups, scene, directions, distance, nearest, checker_floor)
        rgb = rgb.reshape(size, supersample, size, supersample, 3).mean(axis=(1, 3))
        return jnp.round(jnp.clip(rgb, 0, 1) * 255).astype(jnp.uint8)

    return render


def make_depth_and_ids(mj_model: mujoco.MjModel, camera: Camera,
                       size: int = 32) -> Callable[[jax.Array, jax.Array], tuple[jax.Array, jax.Array]]:
    """Builds ``hits(geom_xpos, geom_xmat) -> (geom_id int32[size, size], distance f32[size, size])``
    for the ray through each pixel's centre (the rays of ``camera_rays(camera, size)``): the id of
    the nearest visible geom and the distance to it from the camera, -1 and inf on a miss. This is
    what ``mj_ray`` computes, for checking the renderer against MuJoCo."""
    groups = _visible_geoms(mj_model)
    origin, directions = _camera_arrays(camera, size)
    geom_ids = jnp.asarray(np.concatenate([g.ids for g in groups]), jnp.int32)

    def hits(geom_xpos: jax.Array, geom_xmat: jax.Array) -> tuple[jax.Array, jax.Array]:
        scene = _pose_scene(groups, geom_xpos, geom_xmat, origin)
        distance, nearest = _nearest_hits(groups, scene, directions)
        geom_id = jnp.where(jnp.isfinite(distance), geom_ids[nearest], -1)
        return geom_id.reshape(size, size), distance.reshape(size, size)

    return hits
