"""Evidence that each learner does its job, at the paper's network sizes, written as one JSON.

    python -m experiments.learner_evidence --out evidence.json            # task images if envs.goals exists
    python -m experiments.learner_evidence --images synthetic --out e.json  # clock-hand stand-ins

* SAC: the point mass reaches its target (threshold 0.15), and a fixed key reproduces the curve.
* VICE: held-out AUC of goal examples against random-state images, per task (target >= 0.95).
* RND: after training on one set of images, the error on it falls and stays higher on unseen ones.
* VAE: reconstruction loss falls, and a linear probe from the frozen latent mean reaches held-out
  R^2 >= 0.8 on the object's pose: (cos, sin) of the valve angle; (x, y, cos, sin) of the free object;
  each bead's offset. `--image-size` and `--vae-filters` probe a profile's smaller VAE (the `cpu`
  profile's: 16 and 32 32 32).
  `--vae-betas` trains one VAE per beta on the same images. Beside the pass test, two diagnostics
  say why a probe fails: a linear probe from the raw pixels (how linear the pose is in the image)
  and a k-nearest-neighbour probe from the latent (whether the latent holds the pose at all).
  `--vae-encoder-head keypoints` trains the keypoint encoder instead of the authors' (`vae.KeypointTrunk`).

Task images come from `envs.goals` (`make_goal_examples`, `make_random_state_images`); the probe's
labels are the object's pose in each random state.
With `--images synthetic`, a clock hand stands in: its angle for the valve, and angle plus hub
position for the free object; goal examples are those within 0.15 rad of angle 0.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib.util
import json
import sys
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from experiments import point_mass
from experiments.synthetic_images import clock_hand_images
from r3l_jax import rnd, vae, vice
from r3l_jax.config import CONV_DTYPES, VAE_ENCODER_HEADS, Config, pixel_obs_spec

GOAL_ANGLE_TOLERANCE = 0.15
BEADS = tuple(f"bead_{i}" for i in range(4))
PROBE_TASKS = {"valve": ("angle",), "free_object": ("x", "y", "angle"), "beads": BEADS}


def split_images(result) -> tuple[jax.Array, dict]:
    images, labels = result if isinstance(result, tuple) else (result, {})
    images = jnp.asarray(images)
    if images.dtype != jnp.uint8 or images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"expected uint8 images [n, H, W, 3], got {images.dtype} {images.shape}")
    return images, labels


def synthetic_source(size: int):
    """(goal_examples, random_state_images) of the clock-hand stand-ins, same call shape as envs.goals."""

    def goals(task, key, n):
        return clock_hand_images(
            key,
            n,
            size,
            angle_range=(-GOAL_ANGLE_TOLERANCE, GOAL_ANGLE_TOLERANCE),
            free=task == "free_object",
        )

    def random_states(task, key, n, independent=False):  # every stand-in image is independent
        return clock_hand_images(key, n, size, free=task == "free_object")

    return goals, random_states


def task_source(size: int):
    """(goal_examples, random_state_images) of the real tasks: `size`-pixel images from
    `envs.goals`, and the object's pose (each bead's offset), read off the end of `state_obs`, as
    probe labels."""
    from envs import goals

    def pose_labels(task, state_obs):
        if task == "beads":
            return dict(zip(BEADS, state_obs[:, -len(BEADS) :].T))
        cos, sin = state_obs[:, -2], state_obs[:, -1]
        labels = {"angle": np.arctan2(sin, cos)}
        if task == "free_object":
            labels.update(x=state_obs[:, -4], y=state_obs[:, -3])
        return labels

    def goal_examples(task, key, n):
        return goals.make_goal_examples(task, key, n, image_size=size)["pixels"]

    def random_states(task, key, n, independent=False):
        per_rollout = 1 if independent else goals.DECISIONS
        batch = goals.make_random_state_images(task, key, n, per_rollout=per_rollout, image_size=size)
        return batch["pixels"], pose_labels(task, batch["state_obs"])

    return goal_examples, random_states


def probe_targets(labels: dict, names: tuple[str, ...]) -> np.ndarray:
    columns = []
    for name in names:
        if name not in labels:
            raise ValueError(f"the linear probe needs label {name!r}; the image source gave {sorted(labels)}")
        value = np.asarray(labels[name])
        columns += [np.cos(value), np.sin(value)] if name == "angle" else [value]
    return np.stack(columns, axis=1)


def minibatches(key: jax.Array, n: int, batch: int, steps: int):
    for k in jax.random.split(key, steps):
        yield jax.random.randint(k, (batch,), 0, n)


def sac_evidence(iterations: int) -> dict:
    train = point_mass.make_train(point_mass.point_mass_config())
    start = time.perf_counter()
    curve = np.asarray(train(jax.random.key(0), iterations)["eval/final_distance"])
    seconds = time.perf_counter() - start
    again = np.asarray(train(jax.random.key(0), iterations)["eval/final_distance"])
    return {
        "iterations": iterations,
        "updates": iterations * 20,
        "final_distance_first_5": float(curve[:5].mean()),
        "final_distance_last_5": float(curve[-5:].mean()),
        "threshold": 0.15,
        "passed": bool(curve[-5:].mean() < 0.15),
        "reproduced_bitwise": bool(np.array_equal(curve, again)),
        "seconds_with_compile": seconds,
    }


def vice_evidence(config: Config, source, task: str, key: jax.Array, steps: int, n: int) -> dict:
    goals, random_states = source
    keys = jax.random.split(key, 8)
    goal, _ = split_images(goals(task, keys[0], n))
    negative, _ = split_images(random_states(task, keys[1], n))
    held_goal, _ = split_images(goals(task, keys[2], n))
    held_random, _ = split_images(random_states(task, keys[3], n))
    networks = vice.make_networks(config)
    state = vice.init(networks, config, keys[4])
    update = jax.jit(vice.make_update(networks, config))
    batch = config.vice.batch_size
    losses = []
    batches = zip(minibatches(keys[5], n, batch, steps), minibatches(keys[6], n, batch, steps), strict=True)
    for (i, j), key_step in zip(batches, jax.random.split(keys[7], steps), strict=True):
        state, metrics = update(state, {"pixels": goal[i]}, {"pixels": negative[j]}, key_step)
        losses.append(float(metrics["vice/loss"]))
    score = jax.jit(vice.make_reward(networks, config))
    auc = float(vice.roc_auc(*(score(state.params, {"pixels": x}) for x in (held_goal, held_random))))
    return {
        "steps": steps,
        "loss_first_10": np.mean(losses[:10]),
        "loss_last_10": np.mean(losses[-10:]),
        "held_out_auc": auc,
        "passed": auc >= 0.95,
    }


def rnd_evidence(config: Config, source, task: str, key: jax.Array, steps: int, n: int) -> dict:
    """Seen: goal examples (a narrow set of states); unseen: random-state images."""
    goals, random_states = source
    keys = jax.random.split(key, 4)

    def as_obs(images):
        return {
            "pixels": images,
            "claw_qpos": jnp.zeros((len(images), 9)),
            "last_action": jnp.zeros((len(images), 9)),
        }

    seen = as_obs(split_images(goals(task, keys[0], n))[0])
    unseen = as_obs(split_images(random_states(task, keys[1], n))[0])
    networks = rnd.make_networks(config)
    state = rnd.init(networks, config, keys[2])
    error = jax.jit(rnd.make_error(networks))
    before = float(jnp.mean(error(state.predictor_params, state.target_params, seen)))
    update = jax.jit(rnd.make_update(networks, config))
    # The batch a run's predictor trains on: its policy's SAC batch.
    for index in minibatches(keys[3], n, config.sac.batch_size, steps):
        state, _, _ = update(state, {k: v[index] for k, v in seen.items()})
    after_seen = float(jnp.mean(error(state.predictor_params, state.target_params, seen)))
    after_unseen = float(jnp.mean(error(state.predictor_params, state.target_params, unseen)))
    return {
        "steps": steps,
        "seen_error_before": before,
        "seen_error_after": after_seen,
        "unseen_error_after": after_unseen,
        "passed": after_seen < before and after_unseen > after_seen,
    }


def latent_means(encode: Callable, params, images, chunk: int = 256) -> np.ndarray:
    return np.concatenate([np.asarray(encode(params, images[i : i + chunk])) for i in range(0, len(images), chunk)])


def flat_pixels(images) -> np.ndarray:
    return np.asarray(images, np.float32).reshape(len(images), -1) / 255.0


def vae_evidence(config: Config, source, task: str, key: jax.Array, steps: int, n: int, betas) -> dict:
    """One VAE per beta of `betas`, all trained on the same images."""
    _, random_states = source
    keys = jax.random.split(key, 4)
    start = time.perf_counter()
    # Trained on images made as a run makes them; probed on states of independent rollouts.
    train_images, train_labels = split_images(random_states(task, keys[0], n))
    test_images, test_labels = split_images(random_states(task, keys[1], n // 4, independent=True))
    image_seconds = time.perf_counter() - start
    names = PROBE_TASKS[task]
    train_targets, test_targets = probe_targets(train_labels, names), probe_targets(test_labels, names)

    # The three prongs look alike but for their colours: (cos, sin) of 3 x angle is the part of the
    # angle that the shape alone shows. A diagnostic, not part of the pass test.
    def threefold(labels):
        return probe_targets({"angle": 3 * np.asarray(labels["angle"])}, ("angle",))

    # How linear the pose is in the image itself, the ceiling a linear map of pixels reaches.
    pixel_r2 = vae.linear_probe_r2(flat_pixels(train_images), train_targets, flat_pixels(test_images), test_targets)
    results = {"image_seconds": image_seconds, "pixel_linear_probe_held_out_r2": [float(x) for x in pixel_r2]}
    for beta in betas:
        beta_config = dataclasses.replace(config, vae=dataclasses.replace(config.vae, beta=beta))
        networks = vae.make_networks(beta_config)
        start = time.perf_counter()
        state, history = vae.pretrain(networks, beta_config, vae.init(networks, keys[2]), train_images, keys[3], steps)
        train_seconds = time.perf_counter() - start
        encode = jax.jit(functools.partial(vae.encode, networks))
        train_latents, test_latents = (latent_means(encode, state.params, x) for x in (train_images, test_images))
        r2 = vae.linear_probe_r2(train_latents, train_targets, test_latents, test_targets)
        # Far above the held-out R^2, the latent codes the training images' poses but not a new image's.
        train_r2 = vae.linear_probe_r2(train_latents, train_targets, train_latents, train_targets)
        neighbour_r2 = vae.nearest_neighbour_r2(train_latents, train_targets, test_latents, test_targets)
        loss = history["vae/loss"]
        results[f"beta={beta:g}"] = {
            "steps": steps,
            "likelihood": beta_config.vae.likelihood,
            "loss_first_10": float(loss[:10].mean()),
            "loss_last_10": float(loss[-10:].mean()),
            "probe_targets": [f"{'cos/sin ' if t == 'angle' else ''}{t}" for t in names],
            "held_out_r2": [float(x) for x in r2],
            "training_images_r2": [float(x) for x in train_r2],
            "passed": bool(np.all(r2 >= 0.8)),
            "nearest_neighbour_held_out_r2": [float(x) for x in neighbour_r2],
            "train_seconds_with_compile": train_seconds,
        }
        if "angle" in names:
            shape_r2 = vae.linear_probe_r2(train_latents, threefold(train_labels), test_latents, threefold(test_labels))
            results[f"beta={beta:g}"]["held_out_r2_cos_sin_3_angle"] = [float(x) for x in shape_r2]
    return results


def positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--images", choices=["auto", "tasks", "synthetic"], default="auto")
    parser.add_argument("--tasks", nargs="*", default=["valve", "free_object", "beads"])
    parser.add_argument("--only", nargs="*", default=["sac", "vice", "rnd", "vae"])
    parser.add_argument("--vice-steps", type=int, default=500)
    parser.add_argument("--rnd-steps", type=int, default=300)
    parser.add_argument("--vae-steps", type=int, default=3000)
    parser.add_argument("--image-size", type=int, choices=(16, 32, 64), default=32)
    parser.add_argument(
        "--vae-filters", type=int, nargs="+", help="encoder and decoder filters (default: the authors' 64 64 32)"
    )
    parser.add_argument("--vae-batch", type=int, default=256)
    parser.add_argument("--vae-lr", type=float, default=1e-4)
    parser.add_argument("--vae-latent", type=int, default=16, help="the authors: 16 fixed valve, 32 free object")
    parser.add_argument("--vae-upsampling", choices=["transpose", "subpixel"], default="transpose")
    parser.add_argument("--vae-betas", type=positive_float, nargs="+", help="one VAE per beta (default: 0.5)")
    parser.add_argument("--vae-encoder-head", choices=VAE_ENCODER_HEADS, default="flatten")
    parser.add_argument("--vae-likelihood", choices=["bernoulli", "gaussian"], default="bernoulli")
    parser.add_argument("--images-per-set", type=int, default=2000)
    parser.add_argument("--sac-iterations", type=int, default=100)
    parser.add_argument("--conv-dtype", choices=CONV_DTYPES, default="float32")
    args = parser.parse_args()
    use_tasks = args.images == "tasks" or (args.images == "auto" and importlib.util.find_spec("envs.goals"))
    config = Config(obs=pixel_obs_spec(args.image_size), conv_dtype=args.conv_dtype)
    filters = (
        {} if args.vae_filters is None else dict.fromkeys(("conv_filters", "deconv_filters"), tuple(args.vae_filters))
    )
    vae_config = dataclasses.replace(
        config.vae,
        batch_size=args.vae_batch,
        learning_rate=args.vae_lr,
        latent_dim=args.vae_latent,
        upsampling=args.vae_upsampling,
        encoder_head=args.vae_encoder_head,
        likelihood=args.vae_likelihood,
        **filters,
    )
    config = dataclasses.replace(config, vae=vae_config)
    source = task_source(args.image_size) if use_tasks else synthetic_source(args.image_size)
    results = {
        "command": " ".join(["python -m experiments.learner_evidence", *sys.argv[1:]]),
        "device": jax.devices()[0].device_kind,
        "images": "tasks" if use_tasks else "synthetic",
        **{name: value for name, value in vars(args).items() if name != "out"},  # the command names it
    }
    key = jax.random.key(0)
    n = args.images_per_set
    if "sac" in args.only:
        results["sac_point_mass"] = sac_evidence(args.sac_iterations)
    for task in args.tasks:
        key, k_vice, k_rnd, k_vae = jax.random.split(key, 4)
        if "vice" in args.only:
            results[f"vice/{task}"] = vice_evidence(config, source, task, k_vice, args.vice_steps, n)
        if "rnd" in args.only:
            results[f"rnd/{task}"] = rnd_evidence(config, source, task, k_rnd, args.rnd_steps, n)
        if "vae" in args.only and task in PROBE_TASKS:
            betas = args.vae_betas or (config.vae.beta,)
            results[f"vae/{task}"] = vae_evidence(config, source, task, k_vae, args.vae_steps, n, betas)
        print(json.dumps({k: v for k, v in results.items() if task in k}, default=float), flush=True)
    with open(args.out, "w") as f:
        json.dump(results, f, indent=2, default=float)


if __name__ == "__main__":
    main()
