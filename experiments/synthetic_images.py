"""Synthetic stand-ins for task images: a clock hand (a coloured bar from a hub outwards) at a
known angle, optionally at a random position, on a noisy background.

The hand is one-sided, so its angle is visible modulo 2 pi, like a valve with one marked prong;
with `free=True` the hub moves too, like the free object. They exercise the same VICE and VAE
machinery as the renderer's images, with the ground truth known exactly.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

BACKGROUND = jnp.array([90.0, 110.0, 90.0])
HAND = jnp.array([230.0, 60.0, 40.0])
HUB = jnp.array([40.0, 40.0, 200.0])


def render_clock_hand(angle: jax.Array, centre: jax.Array, noise: jax.Array, size: int) -> jax.Array:
    """One uint8 image [size, size, 3]; `centre` in [-1, 1]^2 image coordinates."""
    coords = (jnp.arange(size) + 0.5) / size * 2.0 - 1.0
    y, x = jnp.meshgrid(coords, coords, indexing="ij")
    rel = jnp.stack([x - centre[0], y - centre[1]], axis=-1)
    direction = jnp.array([jnp.cos(angle), jnp.sin(angle)])
    along = jnp.clip(rel @ direction, 0.0, 0.6)
    distance = jnp.linalg.norm(rel - along[..., None] * direction, axis=-1)
    on_hand = (distance < 0.09)[..., None]
    on_hub = (jnp.linalg.norm(rel, axis=-1) < 0.12)[..., None]
    image = jnp.where(on_hub, HUB, jnp.where(on_hand, HAND, BACKGROUND)) + noise
    return jnp.clip(image, 0, 255).astype(jnp.uint8)


def clock_hand_images(
    key: jax.Array,
    n: int,
    size: int = 32,
    *,
    angle_range: tuple[float, float] = (-jnp.pi, jnp.pi),
    free: bool = False,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """`n` images with angles uniform in `angle_range` (and hub positions uniform in +-0.3 if
    `free`), and their ground truth {'angle', 'x', 'y'}."""
    key_angle, key_centre, key_noise = jax.random.split(key, 3)
    angle = jax.random.uniform(key_angle, (n,), minval=angle_range[0], maxval=angle_range[1])
    centre = jax.random.uniform(key_centre, (n, 2), minval=-0.3, maxval=0.3) if free else jnp.zeros((n, 2))
    noise = 12.0 * jax.random.normal(key_noise, (n, size, size, 3))
    images = jax.vmap(render_clock_hand, in_axes=(0, 0, 0, None))(angle, centre, noise, size)
    return images, {"angle": angle, "x": centre[:, 0], "y": centre[:, 1]}
