"""The conv implementations (`Config.conv_impl`): PatchConv computes nn.Conv's and nn.ConvTranspose's
function and gradients from the same parameters, initialises them identically, keeps grouped
convolutions out of programs vmapped over parameters, and every learner gets the same parameters
and outputs from each implementation."""

import dataclasses
import re

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from r3l_jax import rnd, sac, vae, vice
from r3l_jax.config import Config, pixel_obs_spec, tiny
from r3l_jax.networks import PatchConv, example_observation

PATCH_IMPLS = ["patches", "patches_conv", "mixed", "mixed_vjp"]
SIZES = (32, 16, 8, 7, 4)
FLAX_LAYERS = {False: nn.Conv, True: nn.ConvTranspose}


def flax_layer(transposed: bool, strides: int, features: int = 5) -> nn.Module:
    return FLAX_LAYERS[transposed](features, (3, 3), strides=(strides, strides), padding="SAME")


def patch_layers(transposed: bool, strides: int, features: int = 5) -> dict[str, nn.Module]:
    return {impl: PatchConv(features, (3, 3), (strides, strides), transposed, impl) for impl in PATCH_IMPLS}


def random_like(tree, rng: np.random.Generator, scale: float = 0.3):
    return jax.tree.map(lambda x: jnp.asarray(scale * rng.normal(size=x.shape), x.dtype), tree)


def random_params(layer: nn.Module, x: jax.Array, rng: np.random.Generator):
    """Parameters of `layer`'s shapes without running its init (threefry compiles slowly on CPU)."""
    return random_like(jax.eval_shape(layer.init, jax.random.key(0), x), rng)


def assert_trees_close(a, b, atol: float):
    """Same structure and shapes; values within `atol` times the leaf's scale (at least 1): float32
    sums of many terms of either sign differ by rounding in proportion to their terms, not their sum."""
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert x.shape == y.shape
        np.testing.assert_allclose(x, y, rtol=0, atol=atol * max(1.0, float(jnp.max(jnp.abs(y)))))


@pytest.mark.parametrize("transposed", [False, True], ids=["conv", "transposed"])
def test_same_initial_parameters_as_flax(transposed):
    x = jnp.zeros((1, 8, 8, 3))
    want = flax_layer(transposed, 2).init(jax.random.key(0), x)
    for layer in patch_layers(transposed, 2).values():
        assert_trees_close(layer.init(jax.random.key(0), x), want, atol=0)


def output_and_gradients(params, x, cotangent, layer):
    """The layer's output and the gradients of <output, cotangent> by (params, x)."""

    def pullback(params, x):
        return jnp.sum(layer.apply(params, x) * cotangent)

    return layer.apply(params, x), jax.grad(pullback, argnums=(0, 1))(params, x)


@pytest.mark.parametrize("transposed", [False, True], ids=["conv", "transposed"])
@pytest.mark.parametrize("strides", [2, 1])
def test_same_outputs_and_gradients_as_flax(transposed, strides):
    """Input sides 32, 16, 8, 7, 4, 3 channels to 5, from the same parameters."""
    rng = np.random.default_rng(strides)
    reference = flax_layer(transposed, strides)
    params = random_params(reference, jnp.zeros((1, 4, 4, 3)), rng)
    run = jax.jit(output_and_gradients, static_argnums=3)
    for size in SIZES:
        out_size = size * strides if transposed else -(-size // strides)
        x = jnp.float32(rng.normal(size=(2, size, size, 3)))
        cotangent = jnp.float32(rng.normal(size=(2, out_size, out_size, 5)))
        want_out, want_grads = run(params, x, cotangent, reference)
        for impl, layer in patch_layers(transposed, strides).items():
            out, grads = run(params, x, cotangent, layer)
            assert out.shape == want_out.shape
            np.testing.assert_allclose(out, want_out, rtol=0, atol=1e-5, err_msg=f"{impl}, side {size}")
            assert_trees_close(grads, want_grads, atol=1e-5)


def test_any_leading_batch_axes():
    rng = np.random.default_rng(0)
    x = jnp.float32(rng.normal(size=(2, 3, 8, 8, 3)))
    params = random_params(flax_layer(False, 2), x, rng)
    want = flax_layer(False, 2).apply(params, x)
    for layer in patch_layers(False, 2).values():
        np.testing.assert_allclose(layer.apply(params, x), want, rtol=0, atol=1e-5)


@pytest.mark.parametrize("impl", ["mixed", "mixed_vjp"])
def test_mixed_impls_vmapped_over_seeds_match_flax(impl):
    """Windows for the pixel layer (3 channels), lax convs after it: the same outputs and gradients
    as nn.Conv, each of 2 seeds with its own parameters."""
    rng = np.random.default_rng(0)
    for channels in (3, 8):
        x = jnp.float32(rng.normal(size=(2, 2, 8, 8, channels)))  # [seeds, batch, H, W, C]
        per_seed = [random_params(flax_layer(False, 2), x[0], rng) for _ in range(2)]
        params = jax.tree.map(lambda *leaves: jnp.stack(leaves), *per_seed)
        cotangent = jnp.float32(rng.normal(size=(2, 2, 4, 4, 5)))
        run = jax.jit(jax.vmap(output_and_gradients, in_axes=(0, 0, 0, None)), static_argnums=3)
        want_out, want_grads = run(params, x, cotangent, flax_layer(False, 2))
        out, grads = run(params, x, cotangent, patch_layers(False, 2)[impl])
        np.testing.assert_allclose(out, want_out, rtol=0, atol=1e-5, err_msg=f"{channels} channels")
        assert_trees_close(grads, want_grads, atol=1e-5)


@pytest.mark.parametrize("impl", ["lax", "patches", "patches_conv"])
def test_vmap_over_parameters_groups_convolutions_only_for_lax(impl):
    """The cause of the slow vmapped conv learners: a conv whose kernel is vmapped over 2 seeds
    becomes a conv of 2 groups. (patches_conv's window extraction is a depthwise conv: 3 groups, one
    per input channel, whatever the seeds.)"""
    layer = flax_layer(False, 2) if impl == "lax" else patch_layers(False, 2)[impl]
    x = jnp.zeros((2, 8, 8, 8, 3))  # [seeds, batch, H, W, C]
    params = jax.eval_shape(jax.vmap(layer.init), jax.random.split(jax.random.key(0), 2), x)
    loss_grad = jax.grad(lambda p, x: jnp.sum(layer.apply(p, x) ** 2), argnums=(0, 1))
    program = str(jax.make_jaxpr(jax.vmap(loss_grad))(params, x))
    groups = {int(n) for n in re.findall(r"(?:feature|batch)_group_count=(\d+)", program)}
    assert (2 in groups) == (impl == "lax")


def learner_params(config: Config) -> dict:
    key = jax.random.key(0)
    return {
        "sac": sac.init(sac.make_networks(config), config, key).critic_params,
        "vice": vice.init(vice.make_networks(config), config, key).params,
        "rnd": rnd.init(rnd.make_networks(config), config, key).predictor_params,
        "vae": vae.init(vae.make_networks(config), key).params,
    }


def learner_outputs(config: Config, params: dict, obs: dict) -> dict:
    """SAC's Q values, VICE's logit, RND's embedding and the VAE's reconstruction of its mean."""

    def reconstruct(module, pixels):
        return module.decode(module.encode(pixels)[0])

    return {
        "sac": sac.make_networks(config).critic.apply(params["sac"], obs, jnp.zeros((2, config.action_dim))),
        "vice": vice.make_networks(config).classifier.apply(params["vice"], obs),
        "rnd": rnd.make_networks(config).net.apply(params["rnd"], obs),
        "vae": vae.make_networks(config).vae.apply(params["vae"], obs["pixels"], method=reconstruct),
    }


@pytest.mark.parametrize("upsampling", ["transpose", "subpixel"])
def test_learners_have_the_same_parameters_and_outputs_in_each_impl(upsampling):
    """So a checkpoint written with one impl loads into another and computes the same. (Random
    parameters of the right shapes: the inits themselves compile slowly on CPU.)"""
    lax_config = tiny(Config(obs=pixel_obs_spec(16), conv_impl="lax"))
    lax_config = dataclasses.replace(lax_config, vae=dataclasses.replace(lax_config.vae, upsampling=upsampling))
    shapes = jax.eval_shape(lambda: learner_params(lax_config))
    rng = np.random.default_rng(0)
    params = random_like(shapes, rng)
    obs = example_observation(lax_config.obs, (2,))
    obs["pixels"] = jnp.asarray(rng.integers(0, 256, obs["pixels"].shape), jnp.uint8)
    outputs = jax.jit(learner_outputs, static_argnums=0)
    want = outputs(lax_config, params, obs)
    for impl in PATCH_IMPLS:
        config = dataclasses.replace(lax_config, conv_impl=impl)
        assert jax.eval_shape(lambda config=config: learner_params(config)) == shapes
        assert_trees_close(outputs(config, params, obs), want, atol=1e-5)


@pytest.mark.parametrize("impl", ["lax", "patches", "mixed_vjp"])
def test_bfloat16_convs_keep_float32_parameters_outputs_and_gradients(impl):
    """`conv_dtype='bfloat16'` rounds only what the convs multiply: the parameters, the learners'
    outputs and their gradients stay float32 and near the float32 values. (Gradients are compared
    as whole vectors: a rounded feature that flips a ReLU of these tiny nets moves single entries.)"""
    config = tiny(Config(obs=pixel_obs_spec(16), conv_impl=impl))
    bfloat16 = dataclasses.replace(config, conv_dtype="bfloat16")
    shapes = jax.eval_shape(lambda: learner_params(config))
    assert jax.eval_shape(lambda: learner_params(bfloat16)) == shapes
    rng = np.random.default_rng(1)
    params = random_like(shapes, rng)
    obs = example_observation(config.obs, (2,))
    obs["pixels"] = jnp.asarray(rng.integers(0, 256, obs["pixels"].shape), jnp.uint8)

    @jax.jit
    def outputs_and_gradients(params):
        def totals(params, config):
            return {name: jnp.sum(y) for name, y in learner_outputs(config, params, obs).items()}

        return {
            name: (learner_outputs(c, params, obs), jax.jacrev(totals)(params, c))
            for name, c in (("float32", config), ("bfloat16", bfloat16))
        }

    results = outputs_and_gradients(params)
    assert {x.dtype for x in jax.tree.leaves(results["bfloat16"])} == {jnp.dtype(jnp.float32)}
    (outputs, gradients), (want_outputs, want_gradients) = results["bfloat16"], results["float32"]
    assert_trees_close(outputs, want_outputs, atol=3e-2)
    for learner in outputs:
        got, want = (ravel_pytree(g[learner][learner])[0] for g in (gradients, want_gradients))
        assert jnp.linalg.norm(got - want) < 0.15 * jnp.linalg.norm(want), learner
