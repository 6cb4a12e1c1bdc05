"""VICE: hand-computed loss (jitted and not, pixels and state), the three mixup modes, reward =
logit, AUC, separating synthetic goal images from random ones, and state clusters."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.synthetic_images import clock_hand_images
from r3l_jax import vice
from r3l_jax.config import Config, pixel_obs_spec, state_obs_spec, tiny

CONFIG = tiny(Config(obs=pixel_obs_spec(16)))
STATE_CONFIG = tiny(Config(obs=state_obs_spec(5)))
JIT_OR_NOT = pytest.mark.parametrize("transform", [lambda f: f, jax.jit], ids=["eager", "jit"])


def with_vice(config, **changes):
    return dataclasses.replace(config, vice=dataclasses.replace(config.vice, **changes))


def images(key, n):
    return jax.random.randint(key, (n, 16, 16, 3), 0, 256).astype(jnp.uint8)


def classifier_batch(config, key, n):
    """What the classifier of `config` reads: 16x16 images, or 5-vectors under 'state'."""
    if config.obs.image_key is None:
        return {"state": jax.random.normal(key, (n, 5))}
    return {"pixels": images(key, n)}


def test_mixup_modes():
    x, v = images(jax.random.key(0), 6), jax.random.normal(jax.random.key(2), (6, 5))
    labels = jnp.array([1.0, 1, 1, 0, 0, 0])
    key = jax.random.key(1)
    lam = jax.random.uniform(jax.random.split(key)[0], (6,))
    partner = jax.random.permutation(jax.random.split(key)[1], 6)
    unit = x.astype(jnp.float32) / 127.5 - 1
    both, both_y = vice.mixup({"pixels": x, "state": v}, labels, key, "images_and_labels")
    np.testing.assert_allclose(both_y, lam * labels + (1 - lam) * labels[partner], rtol=1e-6)
    np.testing.assert_allclose(
        both["pixels"], lam[:, None, None, None] * unit + (1 - lam[:, None, None, None]) * unit[partner], atol=1e-6
    )
    np.testing.assert_allclose(both["state"], lam[:, None] * v + (1 - lam[:, None]) * v[partner], atol=1e-6)
    label_only, label_y = vice.mixup({"pixels": x, "state": v}, labels, key, "labels_only")
    np.testing.assert_allclose(label_only["pixels"], unit)  # the authors' quirk: inputs stay unmixed
    np.testing.assert_array_equal(label_only["state"], v)
    np.testing.assert_allclose(label_y, both_y)
    none, none_y = vice.mixup({"pixels": x}, labels, key, "none")
    np.testing.assert_allclose(none["pixels"], unit)
    np.testing.assert_array_equal(none_y, labels)


@JIT_OR_NOT
@pytest.mark.parametrize("base", [CONFIG, STATE_CONFIG], ids=["pixels", "state"])
def test_loss_matches_hand_computation(transform, base):
    config = with_vice(base, mixup="images_and_labels")
    networks = vice.make_networks(config)
    state = vice.init(networks, config, jax.random.key(0))
    goal, negative = (classifier_batch(config, jax.random.key(k), 4) for k in (1, 2))
    key = jax.random.key(3)
    loss, _ = transform(vice.make_losses(networks, config))(state.params, goal, negative, key)
    both = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), goal, negative)
    mixed_x, mixed_y = vice.mixup(both, jnp.array([1.0] * 4 + [0.0] * 4), key, "images_and_labels")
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
        reward(state.params, obs), networks.classifier.apply(state.params, {"pixels": obs["pixels"]})
    )
    with pytest.raises(ValueError, match="does not match the config"):
        jax.jit(reward)(state.params, dict(obs, pixels=images(jax.random.key(1), 3)[:, :8]))
    update = vice.make_update(networks, CONFIG)
    goal = {"pixels": images(jax.random.key(2), 2)}
    with pytest.raises(ValueError, match="config expects"):
        update(state, {"pixels": goal["pixels"][:, :8]}, goal, jax.random.key(0))
    with pytest.raises(ValueError, match="one batch axis"):
        update(state, goal, {"pixels": goal["pixels"][None]}, jax.random.key(0))


def test_roc_auc_by_hand():
    np.testing.assert_allclose(vice.roc_auc(jnp.array([3.0, 1.0]), jnp.array([2.0, 0.0])), 0.75)
    np.testing.assert_allclose(vice.roc_auc(jnp.array([1.0]), jnp.array([1.0])), 0.5)


def rows(batch, index):
    return {name: x[index] for name, x in batch.items()}


def train(config, goal, negative, steps, key):
    """`steps` jitted VICE updates on minibatches of 32 drawn from the `goal` and `negative` dicts."""
    networks = vice.make_networks(config)
    state = vice.init(networks, config, jax.random.key(0))
    update = jax.jit(vice.make_update(networks, config))
    for step_key in jax.random.split(key, steps):
        key_goal, key_negative, key_update = jax.random.split(step_key, 3)
        pick_goal = jax.random.randint(key_goal, (32,), 0, vice.batch_size(goal))
        pick_negative = jax.random.randint(key_negative, (32,), 0, vice.batch_size(negative))
        state, metrics = update(state, rows(goal, pick_goal), rows(negative, pick_negative), key_update)
    assert not bool(metrics["vice/nonfinite"])
    return networks, state


def test_separates_goal_images_from_random_ones():
    """Tiny classifier, 300 steps on 16x16 clock hands: goal |angle| < 0.15 vs uniform angles."""
    config = with_vice(CONFIG, learning_rate=1e-3, batch_size=32)
    goal, _ = clock_hand_images(jax.random.key(1), 200, 16, angle_range=(-0.15, 0.15))
    negative, _ = clock_hand_images(jax.random.key(2), 400, 16)
    networks, state = train(config, {"pixels": goal}, {"pixels": negative}, 300, jax.random.key(3))
    held_goal, _ = clock_hand_images(jax.random.key(4), 200, 16, angle_range=(-0.15, 0.15))
    held_random, _ = clock_hand_images(jax.random.key(5), 200, 16)
    logits = [networks.classifier.apply(state.params, {"pixels": x}) for x in (held_goal, held_random)]
    assert float(vice.roc_auc(*logits)) > 0.9


def test_state_classifier_separates_two_gaussian_clusters():
    """An MLP on the 'state' vector alone (no conv trunk; other keys ignored), 200 steps: goal
    states around +0.5 against replay states around -0.5, both with std 0.5 per coordinate."""
    config = with_vice(STATE_CONFIG, learning_rate=1e-3, batch_size=32)

    def cluster(key, n, centre):
        return {"state": centre + 0.5 * jax.random.normal(key, (n, 5)), "pixels": jnp.zeros((n, 1), jnp.uint8)}

    networks, state = train(
        config, cluster(jax.random.key(1), 200, 0.5), cluster(jax.random.key(2), 200, -0.5), 200, jax.random.key(3)
    )
    assert set(state.params["params"]) == {"MLP_0"}
    reward = jax.jit(vice.make_reward(networks, config))
    logits = [reward(state.params, cluster(jax.random.key(k), 200, c)) for k, c in ((4, 0.5), (5, -0.5))]
    assert float(vice.roc_auc(*logits)) > 0.95
