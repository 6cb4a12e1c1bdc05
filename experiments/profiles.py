"""What a run is: the iteration's settings plus its length, evaluation and checkpoint cadence.

Profiles:
- `paper`: the paper's hyper-parameters (Appendix B, bold values) and the authors' H, replay and
  VAE sizes; meant for an accelerator. Step budgets (`_STEPS`): the authors' configs allowed up to
  4 M env steps per run (facts section 4.10) but their run lengths are not published; 1 M for the
  two fixed-base tasks and 2 M for the free object (the task the paper calls hardest, Fig. 4) are
  a quarter and a half of that cap.
- `cpu`: for a 2-core CPU. Sizes changed from `paper`: 16x16 images instead of 32x32 (a quarter
  of the render and conv work; the valve's angle, the beads and the object's pose stay legible,
  see `envs.show`), conv trunks of 16 filters instead of 64, MLPs of 128 units instead of 512 (the
  SAC MLPs, not the convs, were the largest cost on 2 cores:
  benchmarks/results/decisions_without_raw_output.md),
  a SAC batch of 128 (RND's predictor trains on the same batch; at 64 an env step is 1.35x faster
  but R3L misses the valve claim at seeds 0-2: `experiments/results/valve_r3l_sac_batch64_cpu_2core/`)
  and a VICE batch of 64, a 100 K replay, a VAE of 32 filters pretrained for 2,000 steps on 2,000
  images.
  Three options beyond the paper, applied to every method alike, make it learn (measured on the
  valve, R3L, 3 seeds: `experiments/results/valve_options_cpu_2core/`): the VICE classifier and
  RND read the frozen VAE's latent (`reward_obs="latent"`: no convolution in any update, so a
  cycle runs faster, `benchmarks/results/train_throughput_latent_cpu_2core.txt`; methods without
  a VAE keep pixels), and 3-step returns with LayerNorm critics (without them R3L is far from the
  goal at 90 K env steps).
  Budgets: the valve's 150 K env steps per seed are where R3L meets the valve claim (within 15
  degrees from at least 7 of the 8 starts, on average over seeds) at each of its last three
  evaluations, in the same results, and again at seeds 100-102 and 300-302
  (`experiments/results/valve_seeds_100_102_cpu_2core/`, `experiments/results/valve_seeds_300_302_cpu_2core/`).
  The beads' VAE trains at Adam 1e-3 instead of the authors' 1e-4: in its 2,000 steps the slower
  rate leaves the beads' offsets weakly in the latent (held-out linear R^2 0.48-0.62, against
  0.94-0.95 from the pixels), 1e-3 holds them better (linear 0.59-0.79, nearest-neighbour
  0.86-0.92; `experiments/results/vae_probe_beads_cpu_2core.md`), and R3L then learns the beads:
  6.7 of the 8 starts solved at 250 K env steps, and at least 6 at every evaluation from 190 K on,
  against 1.0 of 8 at 150 K with the 1e-4 VAE (`experiments/results/beads_r3l_vae_lr1e-3_cpu_2core/`,
  `experiments/results/beads_r3l_options_cpu_2core/`). The valve and the free object keep 1e-4,
  the rate their runs were measured at.
  Budgets: the beads' 250 K env steps per seed are where R3L holds the beads' claim (at least 6 of
  8 starts solved, mean over seeds) at each of its last seven evaluations, in that run. The free
  object's 30 K is still the budget cut to the time that the valve's sweep of five methods and 10
  seeds took before the options (`experiments/results/valve_cpu_2core/`), at which no method learns;
  R3L does not learn it at 150 K either, with a VAE that holds the object's yaw (keypoints, 32x32:
  `experiments/results/free_object_r3l_kp32_cpu_2core/`), so no budget is measured for it yet. Fig. 4's
  easiest cell (SAC from the true state with resets) gets below 0.15 from 180 K and solves every start
  by 300 K (`experiments/results/fig4_free_object_300k_cpu_2core/`): the budget waits for the other
  cells at 300 K.
- `smoke`: toy sizes that run in seconds, for tests; never for results.
"""

from __future__ import annotations

import dataclasses

from r3l_jax.config import Config, tiny
from r3l_jax.iteration import IterationConfig, default_learner

PROFILES = ("paper", "cpu", "smoke")
EVALUATIONS_PER_RUN = 20
CPU_IMAGE_SIZE = 16  # the valve's angle, each bead and the object's pose stay legible (envs.show)
# Adam's rate for each task's VAE in the `cpu` profile's 2,000 pretraining steps (module docstring).
CPU_VAE_LEARNING_RATES = {"valve": 1e-4, "beads": 1e-3, "free_object": 1e-4}


# How long a run lasts and how often it evaluates and saves: none of them changes a training
# number, so a resumed run may change them (a larger env_steps extends a finished run).
SCHEDULE_FIELDS = ("env_steps", "eval_every", "checkpoint_every")
# How fast a run goes, never its numbers (tests/test_iteration.py proves them bitwise equal): a
# resumed run may change them, and a run directory written before one existed still resumes.
SPEED_FIELDS = ("iteration.overlap_physics",)
RESUMABLE_CHANGES = SCHEDULE_FIELDS + SPEED_FIELDS
# Config keys added after runs were made, each with the value all those runs had: a run directory
# written before the key existed resumes when this run has that value.
ADDED_FIELDS = {
    "iteration.learner.vae.encoder_head": "flatten",
    "iteration.extrinsic_weights": [1.0, 1.0],
    "iteration.rnd_weights": [1.0, 1.0],
    "iteration.contacts": "object",
    "iteration.vice_cadence": "cycle",
    "iteration.reward_obs": "pixels",
    "iteration.learner.sac.critic_layer_norm": False,
    "iteration.learner.sac.n_step": 1,
    "iteration.handover_finger_reset": 0,
    "iteration.learner.vice.obs": None,
    "iteration.learner.extrinsic_reward_centering": False,
}
# Config keys of settings removed because no code read them: a run directory written with one
# resumes whatever it held, since it changed no number.
REMOVED_FIELDS = ("iteration.learner.rnd.batch_size", "iteration.learner.vice.steps_per_epoch")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    iteration: IterationConfig
    env_steps: int  # per seed, all policies' steps together
    eval_every: int  # env steps per seed between evaluations
    checkpoint_every: int  # cycles between checkpoints (and one at the end)
    goal_examples: int = 200  # per classifier (the authors' example script: 200 for training)
    vae_images: int = 20_000  # random-state images for the VAE (Appendix B: "sampled random states")
    vae_steps: int = 20_000
    seed: int = 0

    def __post_init__(self):
        for name in ("env_steps", "eval_every", "checkpoint_every", "goal_examples", "vae_images", "vae_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


# Env steps per seed of a `paper` run. The authors' configs allowed up to 4 M (facts section 4.10);
# their actual run lengths are not published.
_STEPS = {
    "paper": {"valve": 1_000_000, "beads": 1_000_000, "free_object": 2_000_000},
    "cpu": {"valve": 150_000, "beads": 250_000, "free_object": 30_000},
}


def evaluation_interval(env_steps: int) -> int:
    return max(env_steps // EVALUATIONS_PER_RUN, 1)


def _cpu_learner(task: str) -> Config:
    base = default_learner(task)
    convs = (16, 16, 16)
    return dataclasses.replace(
        base,
        sac=dataclasses.replace(
            base.sac, conv_filters=convs, hidden=(128, 128), batch_size=128, n_step=3, critic_layer_norm=True
        ),
        vice=dataclasses.replace(base.vice, conv_filters=convs, hidden=(128,), batch_size=64),
        rnd=dataclasses.replace(base.rnd, conv_filters=convs, hidden=(128,), embedding_dim=64),
        vae=dataclasses.replace(
            base.vae,
            conv_filters=(32, 32, 32),
            deconv_filters=(32, 32, 32),
            batch_size=128,
            learning_rate=CPU_VAE_LEARNING_RATES[task],
        ),
    )


def make_run_config(profile: str, task: str, method: str, **iteration_overrides) -> RunConfig:
    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}; valid profiles: {', '.join(PROFILES)}")
    if profile == "smoke":
        defaults = {"turn_length": 5, "image_size": 16, "replay_capacity": 200, "vice_steps": 2}
        iteration = IterationConfig(
            task=task, method=method, learner=tiny(default_learner(task)), **(defaults | iteration_overrides)
        )
        return RunConfig(
            iteration, env_steps=20, eval_every=10, checkpoint_every=1, goal_examples=8, vae_images=16, vae_steps=3
        )
    learner = default_learner(task) if profile == "paper" else _cpu_learner(task)
    defaults = (
        {"replay_capacity": 500_000}
        if profile == "paper"
        else {"replay_capacity": 100_000, "image_size": CPU_IMAGE_SIZE, "reward_obs": "latent"}
    )
    iteration = IterationConfig(task=task, method=method, learner=learner, **(defaults | iteration_overrides))
    steps = _STEPS[profile][task]
    vae = (
        {"vae_images": 20_000, "vae_steps": 20_000} if profile == "paper" else {"vae_images": 2_000, "vae_steps": 2_000}
    )
    return RunConfig(iteration, env_steps=steps, eval_every=evaluation_interval(steps), checkpoint_every=100, **vae)


# Env steps/s per seed of R3L on the valve (one program per cycle) by profile and seeds per device, as
# measured: `cpu` on a 2-core CPU with nothing else running, benchmarks/results/train_throughput_seeds_cpu_2core.txt;
# `paper` on one H100, benchmarks/results/train_throughput_tiles_h100.txt. Other methods and tasks differ.
MEASURED_RATES = {"cpu": {3: 75.8, 10: 35.2}, "paper": {1: 857.9, 10: 231.0}}


def estimated_rate(profile: str, seeds_per_device: int) -> float | None:
    """Env steps/s per seed from `MEASURED_RATES` (None for a profile with none): the time of an env
    step, across the seeds a device holds, taken as linear in their number through the two measured
    points, as a vmapped batch costs a fixed part plus a part per seed."""
    if profile not in MEASURED_RATES:
        return None
    (s0, r0), (s1, r1) = sorted(MEASURED_RATES[profile].items())
    per_seed = (1 / r1 - 1 / r0) / (s1 - s0)
    return 1 / (1 / r0 + per_seed * (seeds_per_device - s0))
