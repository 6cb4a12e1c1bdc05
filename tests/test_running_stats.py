"""Running reward scales: one update by hand, and the fixed points of the paper's and the
authors' normalisation."""

import jax
import jax.numpy as jnp
import numpy as np

from r3l_jax.running_stats import RunningScale, init_running_scale, normalize

COEF, FLOOR = 0.99, 1e-3


def test_one_update_by_hand():
    raw = jnp.array([0.0, 4.0])  # std 2
    normalized, stats = normalize(RunningScale(jnp.array(2.0)), raw, coefficient=COEF, floor=FLOOR)
    np.testing.assert_allclose(normalized, [0.0, 2.0])  # divided by the scale before the update
    np.testing.assert_allclose(stats.scale, 0.99 * 2 + 0.01 * 2)
    _, stats = normalize(RunningScale(jnp.array(2.0)), raw, coefficient=COEF, floor=FLOOR, of_normalized=True)
    np.testing.assert_allclose(stats.scale, 0.99 * 2 + 0.01 * 1)  # std of raw / 2
    clipped, _ = normalize(init_running_scale(), raw, coefficient=COEF, floor=FLOOR, clip=(0.0, 3.0))
    np.testing.assert_allclose(clipped, [0.0, 3.0])
    _, stats = normalize(init_running_scale(), jnp.zeros(3), coefficient=COEF, floor=FLOOR)
    np.testing.assert_allclose(stats.scale, 0.99 + 0.01 * FLOOR)  # the floor keeps it positive


def fixed_point(of_normalized, raw_std=9.0, steps=3000):
    def body(stats, key):
        raw = raw_std * jax.random.normal(key, (256,))
        return normalize(stats, raw, coefficient=COEF, floor=FLOOR, of_normalized=of_normalized)[1], None

    stats, _ = jax.lax.scan(body, init_running_scale(), jax.random.split(jax.random.key(0), steps))
    return float(stats.scale)


def test_paper_tracks_the_raw_std_and_authors_its_square_root():
    np.testing.assert_allclose(fixed_point(False), 9.0, rtol=0.03)
    np.testing.assert_allclose(fixed_point(True), 3.0, rtol=0.03)
