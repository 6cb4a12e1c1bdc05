"""VICE: hand-computed loss (jitted and not), the three mixup modes, reward = logit, AUC, and
separating synthetic goal images from random ones."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.synthetic_images import clock_hand_images
from r3l_jax import vice
from r3l_jax.config import Config, pixel_obs_spec, tiny

CONFIG = tiny(Config(obs=pixel_obs_spec(16)))
JIT_OR_NOT = pytest.mark.parametrize("transform", [lambda f: f, jax.jit], ids=["eager", "jit"])


def with_mixup(mode):
    return dataclasses.replace(CONFIG, vice=dataclasses.replace(CONFIG.vice, mixup=mode))


def images(key, n):
    return jax.random.randint(key, (n, 16, 16, 3), 0, 256).astype(jnp.uint8)


def test_sigmoid_cross_entropy_by_hand():
    # logit 0: log 2 whatever the label; logit 2, label 1: log(1 + e^-2); label 0.25 soft.
    got = vice.sigmoid_cross_entropy(jnp.array([0.0, 2.0, 2.0]), jnp.array([0.3, 1.0, 0.25]))
    expected = [np.log(2), np.log1p(np.exp(-2)), 0.25 * np.log1p(np.exp(-2)) + 0.75 * np.log1p(np.exp(2))]
    np.testing.assert_allclose(got, expected, rtol=1e-6)


def test_mixup_modes():
    x = images(jax.random.key(0), 6)
    labels = jnp.array([1.0, 1, 1, 0, 0, 0])
    key = jax.random.key(1)
    lam = jax.random.uniform(jax.random.split(key)[0], (6,))
    partner = jax.random.permutation(jax.random.split(key)[1], 6)
    unit = x.astype(jnp.float32) / 127.5 - 1
    both_x, both_y = vice.mixup(x, labels, key, "images_and_labels")
    np.testing.assert_allclose(both_y, lam * labels + (1 - lam) * labels[partner], rtol=1e-6)
    np.testing.assert_allclose(
        both_x, lam[:, None, None, None] * unit + (1 - lam[:, None, None, None]) * unit[partner], atol=1e-6
    )
    label_x, label_y = vice.mixup(x, labels, key, "labels_only")
    np.testing.assert_allclose(label_x, unit)  # the authors' quirk: images stay unmixed
    np.testing.assert_allclose(label_y, both_y)
    none_x, none_y = vice.mixup(x, labels, key, "none")
    np.testing.assert_allclose(none_x, unit)
    np.testing.assert_array_equal(none_y, labels)


@JIT_OR_NOT
def test_loss_matches_hand_computation(transform):
    config = with_mixup("images_and_labels")
    networks = vice.make_networks(config)
    state = vice.init(networks, config, jax.random.key(0))
    goal, negative, key = images(jax.random.key(1), 4), images(jax.random.key(2), 4), jax.random.key(3)
    loss, _ = transform(vice.make_losses(networks, config))(state.params, goal, negative, key)
    mixed_x, mixed_y = vice.mixup(
        jnp.concatenate([goal, negative]), jnp.array([1.0] * 4 + [0.0] * 4), key, "images_and_labels"
    )
    p = jax.nn.sigmoid(networks.classifier.apply(state.params, mixed_x))
    expected = -np.mean(mixed_y * np.log(p) + (1 - mixed_y) * np.log(1 - p))
    np.testing.assert_allclose(loss, expected, rtol=1e-5)


def test_reward_is_the_logit_and_checks_shapes():
    networks = vice.make_networks(CONFIG)
    state = vice.init(networks, CONFIG, jax.random.key(0))
    obs = {
        "pixels": images(jax.random.key(1), 3),
        "claw_qpos": jnp.zeros((3, 9)),
        "last_action": jnp.zeros((3, 9)),
    }
    reward = vice.make_reward(networks, CONFIG)
    np.testing.assert_allclose(
        reward(state.params, obs), networks.classifier.apply(state.params, obs["pixels"])
    )
    with pytest.raises(ValueError, match="does not match the config"):
        jax.jit(reward)(state.params, dict(obs, pixels=images(jax.random.key(1), 3)[:, :8]))
    with pytest.raises(ValueError, match="config expects"):
        vice.make_update(networks, CONFIG)(
            state, images(jax.random.key(2), 2)[:, :8], images(jax.random.key(2), 2), jax.random.key(0)
        )


def test_roc_auc_by_hand():
    np.testing.assert_allclose(vice.roc_auc(jnp.array([3.0, 1.0]), jnp.array([2.0, 0.0])), 0.75)
    np.testing.assert_allclose(vice.roc_auc(jnp.array([1.0]), jnp.array([1.0])), 0.5)


def test_separates_goal_images_from_random_ones():
    """Tiny classifier, 300 steps on 16x16 clock hands: goal |angle| < 0.15 vs uniform angles."""
    config = dataclasses.replace(
        CONFIG, vice=dataclasses.replace(CONFIG.vice, learning_rate=1e-3, batch_size=32)
    )
    networks = vice.make_networks(config)
    state = vice.init(networks, config, jax.random.key(0))
    goal, _ = clock_hand_images(jax.random.key(1), 200, 16, angle_range=(-0.15, 0.15))
    negative, _ = clock_hand_images(jax.random.key(2), 400, 16)
    update = jax.jit(vice.make_update(networks, config))
    for key in jax.random.split(jax.random.key(3), 300):
        key_goal, key_negative, key_update = jax.random.split(key, 3)
        state, metrics = update(
            state,
            goal[jax.random.randint(key_goal, (32,), 0, 200)],
            negative[jax.random.randint(key_negative, (32,), 0, 400)],
            key_update,
        )
    assert not bool(metrics["vice/nonfinite"])
    held_goal, _ = clock_hand_images(jax.random.key(4), 200, 16, angle_range=(-0.15, 0.15))
    held_random, _ = clock_hand_images(jax.random.key(5), 200, 16)
    logits = [networks.classifier.apply(state.params, x) for x in (held_goal, held_random)]
    assert float(vice.roc_auc(*logits)) > 0.9
