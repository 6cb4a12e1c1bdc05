"""beta-VAE: KL and likelihoods by hand, the loss by hand (jitted and not), pretraining lowers the
loss (and its bar changes no number), the frozen encoding is deterministic, and the linear probe."""

import dataclasses
import io
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.synthetic_images import clock_hand_images
from r3l_jax import vae
from r3l_jax.config import VAE_ENCODER_HEADS, Config, pixel_obs_spec, tiny

CONFIG = tiny(Config(obs=pixel_obs_spec(16)))
JIT_OR_NOT = pytest.mark.parametrize("transform", [lambda f: f, jax.jit], ids=["eager", "jit"])


@pytest.fixture(scope="module")
def setup():
    networks = vae.make_networks(CONFIG)
    return networks, vae.init(networks, jax.random.key(0))


def test_kl_and_likelihoods_by_hand():
    # KL(N(1, e^0) || N(0, 1)) = 0.5 (1 + 1 - 1 - 0) = 0.5; with log_var = log 2: 0.5 (2 - 1 - log 2).
    got = vae.gaussian_kl(jnp.array([[1.0, 0.0]]), jnp.array([[0.0, np.log(2.0)]]))
    np.testing.assert_allclose(got, [0.5 + 0.5 * (1 - np.log(2))], rtol=1e-6)
    logits, pixels = jnp.zeros((1, 1, 1, 2)), jnp.array([[[[0, 255]]]], jnp.uint8)
    np.testing.assert_allclose(vae.reconstruction_nll(logits, pixels, "bernoulli", 0.1), [2 * np.log(2)], rtol=1e-6)
    gaussian = 2 * (0.5 * (0.5 / 0.1) ** 2 + np.log(0.1) + 0.5 * np.log(2 * np.pi))
    np.testing.assert_allclose(vae.reconstruction_nll(logits, pixels, "gaussian", 0.1), [gaussian], rtol=1e-5)


@JIT_OR_NOT
def test_loss_matches_hand_computation(setup, transform):
    networks, state = setup
    pixels, _ = clock_hand_images(jax.random.key(1), 4, 16)
    key = jax.random.key(2)
    loss, (nll, kl) = transform(vae.make_losses(networks, CONFIG))(state.params, pixels, key)
    logits, mean, log_var = networks.vae.apply(state.params, pixels, key)
    x = np.asarray(pixels, np.float64) / 255
    p = np.asarray(jax.nn.sigmoid(logits), np.float64)
    expected_nll = -np.sum(x * np.log(p) + (1 - x) * np.log(1 - p), axis=(1, 2, 3))
    expected_kl = 0.5 * np.sum(mean**2 + np.exp(log_var) - 1 - log_var, axis=1)
    np.testing.assert_allclose(loss, np.mean(expected_nll + 0.5 * expected_kl), rtol=1e-4)
    np.testing.assert_allclose(nll, expected_nll.mean(), rtol=1e-4)
    np.testing.assert_allclose(kl, expected_kl.mean(), rtol=1e-4)


def test_pretraining_lowers_the_loss_and_encoding_is_frozen():
    config = dataclasses.replace(CONFIG, vae=dataclasses.replace(CONFIG.vae, learning_rate=3e-3, batch_size=32))
    networks = vae.make_networks(config)  # the optimizer, and so its learning rate, lives here
    state = vae.init(networks, jax.random.key(0))
    images, _ = clock_hand_images(jax.random.key(3), 256, 16)
    trained, history = vae.pretrain(networks, config, state, images, jax.random.key(4), 150)
    assert history["vae/loss"][-20:].mean() < history["vae/loss"][:5].mean()

    def squared_error(params):
        # The Bernoulli NLL has a large floor (the pixels' own entropy), so judge the reconstruction.
        logits = networks.vae.apply(params, images, jax.random.key(5))[0]
        return float(jnp.mean(jnp.square(jax.nn.sigmoid(logits) - images / 255.0)))

    assert squared_error(trained.params) < 0.5 * squared_error(state.params)
    assert not history["vae/nonfinite"].any()
    first = vae.encode(networks, trained.params, images[:4])
    np.testing.assert_array_equal(first, vae.encode(networks, trained.params, images[:4]))
    assert first.shape == (4, 4)


def test_linear_probe_r2():
    x = jax.random.normal(jax.random.key(0), (200, 3))
    y = np.stack([np.asarray(x @ jnp.array([1.0, -2.0, 0.5])) + 3.0, np.asarray(x[:, 0] ** 2)], axis=1)
    r2 = vae.linear_probe_r2(x[:150], y[:150], x[150:], y[150:], ridge=1e-8)
    np.testing.assert_allclose(r2[0], 1.0, atol=1e-6)  # affine target: perfect
    assert r2[1] < 0.2  # x^2 is not linear in x
    neighbours = vae.nearest_neighbour_r2(x[:150], y[:150], x[150:], y[150:], k=3)
    assert neighbours[1] > 0.5 and neighbours[1] > r2[1] + 0.3  # but it is a function of x


def test_bad_image_shape_is_a_clear_error(setup):
    networks, state = setup
    with pytest.raises(ValueError, match="config expects"):
        vae.make_update(networks, CONFIG)(state, jnp.zeros((2, 32, 32, 3), jnp.uint8), jax.random.key(0))


def test_depth_to_space_and_subpixel_decoder():
    x = jnp.arange(2 * 3 * 8, dtype=jnp.float32).reshape(1, 2, 3, 8)  # C = 2 after a x2 shuffle
    y = vae.depth_to_space(x)
    assert y.shape == (1, 4, 6, 2)
    for i, j, a, b, c in [(0, 0, 0, 0, 0), (1, 2, 1, 0, 1), (0, 1, 1, 1, 0)]:
        assert y[0, 2 * i + a, 2 * j + b, c] == x[0, i, j, (a * 2 + b) * 2 + c]
    config = dataclasses.replace(CONFIG, vae=dataclasses.replace(CONFIG.vae, upsampling="subpixel"))
    networks = vae.make_networks(config)
    state = vae.init(networks, jax.random.key(0))
    logits, _, _ = networks.vae.apply(state.params, jnp.zeros((2, 16, 16, 3), jnp.uint8), jax.random.key(1))
    assert logits.shape == (2, 16, 16, 3)
    # A conv to 4x the channels, not a transposed conv: the option used to be ignored.
    assert state.params["params"]["deconvs_0"]["Conv_0"]["kernel"].shape[-1] == 4 * config.vae.deconv_filters[0]


def test_spatial_soft_argmax_and_keypoint_encoder():
    # One channel peaked at row 0, column 3 (x = +1, y = -1); one at row 2, column 1 (x = -1/3, y = 1/3).
    maps = jnp.full((1, 4, 4, 2), -50.0).at[0, 0, 3, 0].set(50.0).at[0, 2, 1, 1].set(50.0)
    np.testing.assert_allclose(vae.spatial_soft_argmax(maps), [[1.0, -1.0, -1 / 3, 1 / 3]], atol=1e-6)
    np.testing.assert_allclose(vae.spatial_soft_argmax(jnp.zeros((1, 3, 3, 1))), [[0.0, 0.0]], atol=1e-6)
    config = dataclasses.replace(CONFIG, vae=dataclasses.replace(CONFIG.vae, encoder_head="keypoints"))
    networks = vae.make_networks(config)
    state = vae.init(networks, jax.random.key(0))
    assert state.params["params"]["to_moments"]["kernel"].shape[0] == 2 * config.vae.conv_filters[-1]
    pixels, _ = clock_hand_images(jax.random.key(1), 4, 16)
    keypoints = networks.vae.apply(state.params, pixels, method=lambda module, x: module.trunk(x))
    assert keypoints.shape == (4, 2 * config.vae.conv_filters[-1]) and jnp.all(jnp.abs(keypoints) <= 1.0)
    assert vae.encode(networks, state.params, pixels).shape == (4, config.vae.latent_dim)
    assert set(vae.ENCODER_TRUNKS) == set(VAE_ENCODER_HEADS)  # the CLIs' choices are the trunks built
    typo = dataclasses.replace(CONFIG, vae=dataclasses.replace(CONFIG.vae, encoder_head="keypoint"))
    with pytest.raises(ValueError, match="encoder_head must be one of"):
        vae.make_networks(typo)


def test_the_pretraining_bar_shows_the_loss_of_each_chunk_and_changes_no_number(setup, monkeypatch, capsys):
    networks, state = setup
    images, _ = clock_hand_images(jax.random.key(3), 32, 16)
    quiet = vae.pretrain(networks, CONFIG, state, images, jax.random.key(4), 4)
    monkeypatch.setattr(vae, "LOSS_EVERY", 2)
    terminal = io.StringIO()
    terminal.isatty = lambda: True
    monkeypatch.setattr(sys, "stderr", terminal)
    shown = vae.pretrain(networks, CONFIG, state, images, jax.random.key(4), 4, progress=True)
    assert "VAE pretraining: 100%" in terminal.getvalue() and "loss=" in terminal.getvalue()
    for a, b in zip(jax.tree.leaves(quiet), jax.tree.leaves(shown)):
        np.testing.assert_array_equal(a, b)
