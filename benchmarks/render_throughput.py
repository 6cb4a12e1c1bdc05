"""Rendering throughput: our JAX ray caster against per-pixel ``mjx.ray`` and MuJoCo's OpenGL.

For each image size (16, 32, 64), rays per pixel (1, and 4x4 supersampling as R3L's 128x128
render of a 32x32 image) and batch size, this times, in one run on one device:

* ``jax_raycast``: ``envs.render.make_renderer(impl="xla")``, jitted and vmapped over the batch;
* ``jax_tiles``: the same renderer as one GPU kernel over tiles of rays that culls the geoms
  outside each tile (``impl="tiles"``, ``envs.render_tiles``; GPU runs only);
* ``mjx_ray``: one ``mjx.ray`` per ray, vmapped over rays and batch, each ray coloured with its
  hit geom's rgba and box-filtered like ours (no lighting: less work than ours);
* ``opengl``: ``mujoco.Renderer`` frame by frame (CPU only, through OSMesa), rendering
  ``size x supersample`` square and box-filtering, as the authors' pipeline did.

Large batches are cut into chunks (``lax.map``) of at most ``--max-rays-per-chunk`` rays so that
per-ray intermediates fit in memory. Frames/s counts output images.

OpenGL needs OSMesa, software rendering without a display (Debian/Ubuntu)::

    apt-get install -y libosmesa6   # this script then sets MUJOCO_GL=osmesa unless it is set

Without it the ``opengl`` column is skipped with a message.

    python -m benchmarks.render_throughput --out render.json          # 1, 10, 1000, 4096
    python -m benchmarks.render_throughput --quick --out render.json  # small batches (2-core CPU)
    python -m benchmarks.render_throughput --scene my.module:build    # build() -> (MjModel, Camera)
"""

from __future__ import annotations

import ctypes.util
import os

if ctypes.util.find_library("OSMesa"):
    os.environ.setdefault("MUJOCO_GL", "osmesa")  # read when mujoco is imported

import argparse  # noqa: E402
import copy  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402

from envs import render_tiles  # noqa: E402
from envs.render import BACKGROUND_RGB, Camera, camera_rays, make_renderer  # noqa: E402
from envs.render_check import load_scene, random_geom_poses  # noqa: E402

SIZES = (16, 32, 64)
SUPERSAMPLES = (1, 4)
BATCHES = (1, 10, 1000, 4096)
QUICK_BATCHES = (1, 10)
OPENGL_MAX_FRAMES = 100
OURS = ("jax_tiles", "jax_raycast")
METHODS = (*OURS, "mjx_ray", "opengl")


def _box_filter(rgb, size: int, supersample: int):
    """uint8 (size, size, 3) from rgb in [0, 1] at (size x supersample)^2 rays, numpy or jax."""
    rgb = rgb.reshape(size, supersample, size, supersample, 3).mean(axis=(1, 3))
    return (rgb.clip(0, 1) * 255).round().astype(np.uint8)


def make_mjx_ray_renderer(mj_model: mujoco.MjModel, camera: Camera, size: int, supersample: int):
    """Per-pixel ``mjx.ray`` image: each ray's hit geom colour, box-filtered. Collisions are
    switched off in a copy of the model (MJX refuses some pairs; rays do not need them) and a
    dummy material is added when there is none (``mjx.ray`` indexes ``mat_rgba`` regardless)."""
    mj_model = copy.deepcopy(mj_model)
    mj_model.geom_contype[:] = 0
    mj_model.geom_conaffinity[:] = 0
    model = mjx.put_model(mj_model)
    if mj_model.nmat == 0:
        model = model.replace(mat_rgba=jnp.ones((1, 4)))
    data = mjx.make_data(mj_model)
    origin, directions = camera_rays(camera, size * supersample)
    origin, directions = jnp.asarray(origin, jnp.float32), jnp.asarray(directions.reshape(-1, 3), jnp.float32)
    colours = jnp.concatenate([jnp.asarray(mj_model.geom_rgba[:, :3]), jnp.asarray([BACKGROUND_RGB])])

    def render(geom_xpos, geom_xmat):
        posed = data.replace(geom_xpos=geom_xpos, geom_xmat=geom_xmat)
        _, geom_id = jax.vmap(lambda direction: mjx.ray(model, posed, origin, direction))(directions)
        return _box_filter(colours[geom_id], size, supersample)  # id -1 picks the background

    return render


def _batched(render: Callable, rays_per_frame: int, batch: int, max_rays_per_chunk: int) -> Callable:
    chunk = max(1, min(batch, max_rays_per_chunk // rays_per_frame))
    if chunk == batch:
        return jax.jit(jax.vmap(render))
    return jax.jit(lambda xpos, xmat: jax.lax.map(lambda pose: render(*pose), (xpos, xmat), batch_size=chunk))


def _time_calls(call: Callable[[], object], min_seconds: float) -> float:
    """Seconds per call: the fastest of repeated calls lasting at least ``min_seconds`` in all
    (the least disturbed by other work on a shared machine)."""
    durations = []
    while sum(durations) < min_seconds or len(durations) < 3:
        start = time.perf_counter()
        call()
        durations.append(time.perf_counter() - start)
    return min(durations)


def time_jax(
    render: Callable, poses, size: int, supersample: int, batch: int, max_rays_per_chunk: int, min_seconds: float
) -> dict:
    rays_per_frame = (size * supersample) ** 2
    batched = _batched(render, rays_per_frame, batch, max_rays_per_chunk)
    index = np.arange(batch) % len(poses[0])
    geom_xpos, geom_xmat = (jax.device_put(x[index]) for x in poses)
    start = time.perf_counter()
    batched(geom_xpos, geom_xmat).block_until_ready()
    compile_s = time.perf_counter() - start
    seconds = _time_calls(lambda: batched(geom_xpos, geom_xmat).block_until_ready(), min_seconds)
    return {"frames_per_s": batch / seconds, "compile_s": compile_s}


def opengl_renderer(mj_model: mujoco.MjModel, camera: Camera, size: int, supersample: int):
    """``render(geom_xpos, geom_xmat) -> uint8 image`` through ``mujoco.Renderer``, or None
    with the reason when no OpenGL context can be made."""
    try:
        renderer = mujoco.Renderer(mj_model, size * supersample, size * supersample)
    except Exception as error:  # noqa: BLE001 - any GL failure means: skip this column
        return None, f"{type(error).__name__}: {error}"
    mj_data = mujoco.MjData(mj_model)
    free_camera = mujoco.MjvCamera()
    free_camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    free_camera.lookat[:] = camera.lookat
    free_camera.distance, free_camera.azimuth, free_camera.elevation = (
        camera.distance,
        camera.azimuth,
        camera.elevation,
    )
    mj_model.vis.global_.fovy = camera.fovy

    def render(geom_xpos, geom_xmat):
        mj_data.geom_xpos[:] = geom_xpos
        mj_data.geom_xmat[:] = geom_xmat.reshape(-1, 9)
        renderer.update_scene(mj_data, free_camera)
        return _box_filter(renderer.render() / np.float32(255), size, supersample)

    return (renderer, render), None


def time_opengl(render: Callable, poses, batch: int, min_seconds: float) -> dict:
    frames = min(batch, OPENGL_MAX_FRAMES)

    def render_frames():
        for i in range(frames):
            render(poses[0][i % len(poses[0])], poses[1][i % len(poses[0])])

    render_frames()
    return {"frames_per_s": frames / _time_calls(render_frames, min_seconds), "compile_s": 0.0, "frames_timed": frames}


def run(
    scene: str,
    batches,
    sizes,
    supersamples,
    max_rays_per_chunk: int,
    min_seconds: float,
    with_opengl: bool,
    out: str | None = None,
) -> dict:
    """Times every row; with ``out``, the rows so far are written there after each one (a run
    cut short still leaves its numbers)."""
    mj_model, camera = load_scene(scene)
    poses = random_geom_poses(mj_model, 64)
    on_cpu = jax.default_backend() == "cpu"
    rows, notes = [], []

    def record(row: dict) -> None:
        rows.append(row)
        print(_format_row(row), flush=True)
        if out:
            with open(out, "w") as f:
                json.dump({"scene": scene, "partial": True, "rows": rows}, f, indent=2)

    for size in sizes:
        for supersample in supersamples:
            setting = {"size": size, "supersample": supersample, "rays_per_pixel": supersample**2}
            methods = {
                "jax_raycast": make_renderer(mj_model, camera, size, supersample, impl="xla"),
                "mjx_ray": make_mjx_ray_renderer(mj_model, camera, size, supersample),
            }
            # Timed last: the written rows keep both baselines if the kernel fails to compile.
            if not on_cpu and render_tiles.supports(size, supersample):
                methods["jax_tiles"] = make_renderer(mj_model, camera, size, supersample, impl="tiles")
            for method, render in methods.items():
                for batch in batches:
                    record(
                        {
                            "method": method,
                            **setting,
                            "batch": batch,
                            **time_jax(render, poses, size, supersample, batch, max_rays_per_chunk, min_seconds),
                        }
                    )
            if not (with_opengl and on_cpu):
                continue
            gl, reason = opengl_renderer(mj_model, camera, size, supersample)
            if gl is None:
                notes.append(f"opengl skipped: no OSMesa context ({reason}); see this module's docstring")
                print(notes[-1], flush=True)
                with_opengl = False
                continue
            gl_context, render = gl
            for batch in batches:
                record(
                    {"method": "opengl", **setting, "batch": batch, **time_opengl(render, poses, batch, min_seconds)}
                )
            gl_context.close()
    if with_opengl and not on_cpu:
        notes.append("opengl skipped: measured on CPU runs only")
    return {
        "scene": scene,
        "ngeom": mj_model.ngeom,
        "device": str(jax.devices()[0].device_kind),
        "backend": jax.default_backend(),
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "max_rays_per_chunk": max_rays_per_chunk,
        "rows": rows,
        "notes": notes,
        "speedups": speedups(rows),
    }


def _comparisons(methods) -> list[tuple[str, str]]:
    """(ours, versus) pairs: each of our renderers against every method listed after it."""
    order = [m for m in METHODS if m in methods]
    return [(a, b) for i, a in enumerate(order) if a in OURS for b in order[i + 1 :]]


def speedups(rows: list[dict]) -> list[dict]:
    """Each of our renderers' frames/s over each later method's, at equal size, rays per pixel and batch."""
    fps = {(r["method"], r["size"], r["supersample"], r["batch"]): r["frames_per_s"] for r in rows}
    return [
        {
            "method": ours,
            "versus": versus,
            "size": size,
            "supersample": supersample,
            "batch": batch,
            "speedup": fps[ours, size, supersample, batch] / fps[versus, size, supersample, batch],
        }
        for ours, versus in _comparisons({r["method"] for r in rows})
        for method, size, supersample, batch in fps
        if method == versus and (ours, size, supersample, batch) in fps
    ]


def _format_row(row: dict) -> str:
    return (
        f"{row['method']:>12} {row['size']:>3}px {row['rays_per_pixel']:>2} rays/px  B={row['batch']:<5}"
        f" {row['frames_per_s']:>12,.0f} frames/s  (compile {row['compile_s']:.1f} s)"
    )


def table(report: dict) -> str:
    """Markdown table: frames/s per method, and our speed-up over each other method."""
    by_key = {(r["method"], r["size"], r["supersample"], r["batch"]): r["frames_per_s"] for r in report["rows"]}
    methods = [m for m in METHODS if m in {r["method"] for r in report["rows"]}]
    pairs = _comparisons(methods)
    header = ["size", "rays/px", "batch", *[f"{m} fps" for m in methods], *[f"{a} / {b}" for a, b in pairs]]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for size, supersample, batch in sorted({k[1:] for k in by_key}):
        fps = [by_key.get((m, size, supersample, batch)) for m in methods]
        ratios = [[by_key.get((m, size, supersample, batch)) for m in pair] for pair in pairs]
        cells = [f"{size}", f"{supersample**2}", f"{batch}", *[f"{f:,.0f}" if f else "-" for f in fps]]
        cells += [f"{a / b:.1f}" if a and b else "-" for a, b in ratios]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", help="write the JSON report here")
    parser.add_argument("--quick", action="store_true", help=f"batches {QUICK_BATCHES} instead of {BATCHES}")
    parser.add_argument(
        "--scene", default="envs.render_check:dclaw_like", help="MODULE:FUNCTION returning (MjModel, Camera)"
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=SIZES)
    parser.add_argument("--supersamples", type=int, nargs="+", default=SUPERSAMPLES)
    parser.add_argument("--batches", type=int, nargs="+", help="override the batch sizes")
    parser.add_argument("--max-rays-per-chunk", type=int, default=1 << 24)
    parser.add_argument("--min-seconds", type=float, default=1.0, help="time each row for at least this long")
    parser.add_argument("--no-opengl", action="store_true")
    args = parser.parse_args()
    batches = args.batches or (QUICK_BATCHES if args.quick else BATCHES)
    report = run(
        args.scene,
        batches,
        args.sizes,
        args.supersamples,
        args.max_rays_per_chunk,
        args.min_seconds,
        not args.no_opengl,
        args.out,
    )
    print(table(report))
    for note in report["notes"]:
        print(note)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
