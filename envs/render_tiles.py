"""The renderer as one GPU kernel (Pallas) over tiles of rays: same rays, tests and shading as the
XLA caster of ``envs.render``, scheduled for a GPU.

The XLA caster tests every ray against every moving geom and reduces over geoms, so its work
grows with rays x geoms. Here one kernel instance takes one tile of a frame: the sub-pixel rays
of a square block of pixels (``TILE_SIDE_RAYS`` squared), a narrow cone from the camera. Before the
kernel, each moving geom's bounding sphere is tested against each tile's cone; the kernel skips
the geoms outside it (a branch taken by the whole instance), keeps the nearest hit of the rest in
registers, shades it, and writes the tile's box-filtered pixels. The cone test is conservative,
so culling changes no pixel; in the D'Claw scenes a tile meets a few of the moving geoms.

The tile layout needs ``supersample`` to divide ``TILE_SIDE_RAYS`` and the tile's pixels to
divide the image (``supports``). Off a GPU the kernel runs in Pallas' interpreter: correct, slow,
for tests. ``envs.render.make_renderer(..., impl="tiles")`` builds it, and ``impl="auto"`` (the
default) picks it on a GPU wherever ``supports`` holds.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.experimental import pallas as pl

from envs import render as r

TILE_SIDE_RAYS = 16
CULL_MARGIN_RAD = 1e-3  # far above the float32 rounding of the cone test, far below a tile's spread
_PER_GEOM = 18  # camera minus centre (3), rotation rows (9), camera and light in the geom frame (3 + 3)


def supports(size: int, supersample: int) -> bool:
    return TILE_SIDE_RAYS % supersample == 0 and size % (TILE_SIDE_RAYS // supersample) == 0


def _to_tiles(rows_first: np.ndarray, size: int, supersample: int) -> np.ndarray:
    """(..., r) per-ray values, rows first over ``size * supersample`` square rays, as (..., tiles,
    sub-pixels, pixels of the tile): a tile's sub-pixel rays on one axis so that the box filter
    is a sum over it."""
    side, tiles = TILE_SIDE_RAYS // supersample, size // (TILE_SIDE_RAYS // supersample)
    lead = rows_first.shape[:-1]
    a = rows_first.reshape(*lead, tiles, side, supersample, tiles, side, supersample)
    n = len(lead)
    a = a.transpose(*range(n), n, n + 3, n + 2, n + 5, n + 1, n + 4)  # tile y, x; sub y, x; pixel y, x
    return a.reshape(*lead, tiles * tiles, supersample**2, side * side)


def _from_tiles(tiled: jax.Array, size: int, supersample: int) -> jax.Array:
    """(tiles, pixels of the tile) back to (size, size)."""
    side, tiles = TILE_SIDE_RAYS // supersample, size // (TILE_SIDE_RAYS // supersample)
    return tiled.reshape(tiles, tiles, side, side).transpose(0, 2, 1, 3).reshape(size, size)


def _tile_cones(directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis (tiles, 3) and half-angle (tiles,) of the cone holding each tile's rays ((3, tiles, rays))."""
    axis = directions.mean(axis=-1)
    axis /= np.linalg.norm(axis, axis=0)
    cosines = np.einsum("it,itr->tr", axis, directions)
    return axis.T, np.arccos(np.clip(cosines.min(axis=-1), -1, 1))


def _next_power_of_two(n: int) -> int:
    return 1 << max(n - 1, 0).bit_length()


class _Geom(NamedTuple):
    """What the kernel knows of a moving geom when it is built: type, size (3,), rgb (3,) and its
    normal's coefficients (segment, curvature, constant: Vecs)."""

    geom_type: int
    size: np.ndarray
    rgb: np.ndarray
    normal_terms: tuple


class _Pose(NamedTuple):
    """A moving geom's per-frame terms, as scalars read in the kernel: the camera minus its centre,
    its rotation (``_rows``), and the camera and light direction in its frame."""

    offset: tuple
    rotation: tuple
    camera: tuple
    light: tuple

    @classmethod
    def read(cls, parameters_ref, g: int) -> _Pose:
        t = [parameters_ref[g * _PER_GEOM + k] for k in range(_PER_GEOM)]
        return cls(
            tuple(t[:3]),
            tuple(tuple(t[3 + 3 * j + i] for i in range(3)) for j in range(3)),
            tuple(t[12:15]),
            tuple(t[15:18]),
        )


def _geoms(groups: list[r._Geoms]) -> list[_Geom]:
    geoms = []
    for g in groups:
        coefficients = r._normal_coefficients(g.geom_type, g.size)
        geoms += [
            _Geom(g.geom_type, g.size[k], g.rgb[k], tuple(tuple(coefficients[k, 3 * i : 3 * i + 3]) for i in range(3)))
            for k in range(g.ids.size)
        ]
    return geoms


def _nearer_hit(geom: _Geom, parameters_ref, g: int, d: r.Vec, nearest):
    """(distance, index) of each ray's nearest hit so far, with geom number g tested."""
    pose = _Pose.read(parameters_ref, g)
    distance, index = nearest
    entry = r._ENTRY[geom.geom_type](pose.offset, pose.rotation, geom.size, d)
    closer = entry < distance
    return jnp.where(closer, entry, distance), jnp.where(closer, g, index)


def _shade_hits(geom: _Geom, parameters_ref, g: int, d: r.Vec, nearest, checker_floor: bool, colour):
    """``colour`` (a Vec of per-ray channels) with the rays whose nearest hit is geom g shaded."""
    pose = _Pose.read(parameters_ref, g)
    distance, index = nearest
    point = tuple(c + distance * v for c, v in zip(pose.camera, r._into_frame(pose.rotation, d), strict=True))
    if geom.geom_type == r.BOX:
        normal = r._box_normal(point, geom.size)
    else:
        normal = r._surface_normal(point, *geom.normal_terms)
    brightness = r._brightness(normal, pose.light, point, checker_floor and geom.geom_type == r.PLANE)
    return tuple(jnp.where(index == g, float(c) * brightness, old) for c, old in zip(geom.rgb, colour, strict=True))


class TiledScene:
    """A camera's tiles of rays through a model, and the kernel that renders them; see the module."""

    def __init__(self, mj_model: mujoco.MjModel, camera: r.Camera, size: int, supersample: int, checker_floor: bool):
        if not supports(size, supersample):
            raise ValueError(
                f"the tile kernel needs supersample to divide {TILE_SIDE_RAYS} and the image size to be a "
                f"multiple of {TILE_SIDE_RAYS} // supersample; got size {size}, supersample {supersample}"
            )
        self.size, self.supersample, self.checker_floor = size, supersample, checker_floor
        rays = r._prepare_rays(mj_model, camera, size * supersample, checker_floor)
        self.origin, self.moving, self.geoms = rays.origin, rays.moving, _geoms(rays.moving)
        directions = self._tile(rays.directions)
        self.tiles, sub_pixels, pixels = directions.shape[1:]
        self.cone_axis, self.cone_half_angle = _tile_cones(directions.reshape(3, self.tiles, -1))
        static = [self._tile(rays.static_distance), *self._tile(rays.static_rgb.T)]
        self.constants = [jnp.asarray(a) for a in (*directions, *static)]
        self.background = [jnp.asarray(c.mean(axis=1)) for c in static[1:]]
        moving_ids = np.array([i for g in self.moving for i in g.ids], dtype=int)
        self.bound = mj_model.geom_rbound[moving_ids].astype(np.float32)
        self.unbounded = np.array([g.geom_type == r.PLANE for g in self.geoms])  # a plane's rbound is 0
        self.parameters_width = _next_power_of_two(len(self.geoms) * _PER_GEOM)
        self.geoms_width = _next_power_of_two(len(self.geoms))
        per_tile = pl.BlockSpec((1, sub_pixels, pixels), lambda t: (t, 0, 0))
        self.cast_tiles = pl.pallas_call(
            self._kernel,
            out_shape=[jax.ShapeDtypeStruct((self.tiles, pixels), jnp.float32)] * 3,
            grid=(self.tiles,),
            in_specs=[
                pl.BlockSpec((self.parameters_width,), lambda t: (0,)),
                pl.BlockSpec((1, self.geoms_width), lambda t: (t, 0)),
            ]
            + [per_tile] * 7,
            out_specs=[pl.BlockSpec((1, pixels), lambda t: (t, 0))] * 3,
            interpret=jax.default_backend() != "gpu",
        )

    def _tile(self, rows_first: np.ndarray) -> np.ndarray:
        return _to_tiles(rows_first, self.size, self.supersample)

    def frame_inputs(self, geom_xpos, geom_xmat) -> tuple[jax.Array, jax.Array]:
        """The moving geoms' per-frame terms (parameters_width,), and which geoms each tile's cone
        meets (tiles, geoms_width), 1 or 0."""
        scene = r._pose_scene(self.moving, geom_xpos, geom_xmat, self.origin)
        position, rotation = jnp.concatenate(scene.positions), jnp.concatenate(scene.rotations)
        camera_local = jnp.stack([jnp.concatenate(c) for c in zip(*scene.cameras, strict=True)], -1)
        light_local = jnp.stack(r._into_frame(r._rows(rotation), tuple(r._light_direction())), -1)
        offset = self.origin - position
        per_geom = jnp.concatenate([offset, rotation.reshape(-1, 9), camera_local, light_local], -1)
        parameters = jnp.pad(per_geom.reshape(-1), (0, self.parameters_width - per_geom.size))
        distance = jnp.linalg.norm(offset, axis=-1)
        cosine = (-offset @ self.cone_axis.T) / distance[:, None]
        spread = jnp.arcsin(jnp.clip(self.bound / distance, 0, 1))
        meets = jnp.arccos(jnp.clip(cosine, -1, 1)) <= self.cone_half_angle + spread[:, None] + CULL_MARGIN_RAD
        meets = meets | (distance <= self.bound)[:, None] | self.unbounded[:, None]
        return parameters, jnp.pad(meets.T.astype(jnp.int32), ((0, 0), (0, self.geoms_width - len(self.geoms))))

    def _kernel(
        self,
        parameters_ref,
        meets_ref,
        dx_ref,
        dy_ref,
        dz_ref,
        static_distance_ref,
        red_ref,
        green_ref,
        blue_ref,
        *out_refs,
    ):
        """One tile: the nearest hit among the static hit and the moving geoms its cone meets, shaded
        and box-filtered. A geom's per-frame terms are read only where the tile meets it."""
        d = (dx_ref[0], dy_ref[0], dz_ref[0])
        skip = lambda carry: carry  # noqa: E731
        nearest = (static_distance_ref[0], jnp.full(d[0].shape, -1, jnp.int32))
        for g, geom in enumerate(self.geoms):
            test = functools.partial(_nearer_hit, geom, parameters_ref, g, d)
            nearest = jax.lax.cond(meets_ref[0, g] > 0, test, skip, nearest)
        colour = (red_ref[0], green_ref[0], blue_ref[0])
        for g, geom in enumerate(self.geoms):
            shade = functools.partial(_shade_hits, geom, parameters_ref, g, d, nearest, self.checker_floor)
            colour = jax.lax.cond(meets_ref[0, g] > 0, shade, skip, colour)
        for out_ref, channel in zip(out_refs, colour, strict=True):
            out_ref[0] = jnp.mean(channel, axis=0)

    def render(self, geom_xpos: jax.Array, geom_xmat: jax.Array) -> jax.Array:
        channels = (
            self.cast_tiles(*self.frame_inputs(geom_xpos, geom_xmat), *self.constants)
            if self.geoms
            else self.background
        )
        return r._quantize(jnp.stack([_from_tiles(c, self.size, self.supersample) for c in channels], -1))


def make_tiled_renderer(mj_model: mujoco.MjModel, camera: r.Camera, size: int, supersample: int, checker_floor: bool):
    """``render(geom_xpos, geom_xmat) -> uint8[size, size, 3]`` like ``envs.render.make_renderer``."""
    return TiledScene(mj_model, camera, size, supersample, checker_floor).render
