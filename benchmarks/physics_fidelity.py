"""Does the fast physics resolution move the objects as the authors' reference resolution does?

    python -m benchmarks.physics_fidelity [--steps 100] [--contacts claw] [--motion gait] [--out fidelity.json]

Every task's evaluation starts are driven by the scripted finger gait (`envs.scripted`), or with
`--motion random` by random commands, which drive the fingers into each other and the arena, under
`envs.scene.FAST` and under `envs.scene.REFERENCE` (MuJoCo C, 0.0025 s x 40 substeps, Newton with
50 iterations, elliptic cones, condim 4), both on the C engine, with the contact set `--contacts`
(`envs.scene.CONTACT_SETS`; the environments' default unless given).

Contact-rich pushing is chaotic: whether a fingertip lands left or right of a prong's edge decides
the next second, so the reference does not even track itself. The tolerance is therefore the
reference's own spread: the deviation between the reference and the reference started from a
1 mm / 1 mrad perturbed object state. A resolution passes when, averaged over the starts, it stays
within that spread (x `SLACK`), and also within a third of the task's success tolerance over the
first gait cycle, before chaos has had time to act. Separately, under the fast resolution no
contact penetrates by more than 3 mm at any substep and every velocity stays finite and bounded.
"""

from __future__ import annotations

import argparse
import json
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import envs
from envs import dclaw, free_object, scripted
from envs.env import EnvConfig
from envs.scene import CONTACT_SETS, FAST, REFERENCE, PhysicsOptions

PERTURBATION = 1e-3  # m or rad, added to every object coordinate of the start
SLACK = 1.5
MAX_PENETRATION = 0.003
MAX_SPEED = 50.0  # rad/s or m/s: anything faster has exploded
HELD_STEPS = 5  # control steps each random command is held, so the joints reach the ends of their ranges
# Per task, one gait cycle must agree within a third of the success tolerance (valve 15 degrees,
# beads 2 cm, free object 0.15 pose distance ~ 3.75 cm or 27 degrees).
FIRST_CYCLE_TOLERANCE = {"valve": math.radians(5), "beads": 0.0067, "free_object": 0.05}


def random_commands(steps: int) -> np.ndarray:
    """(steps, 9) normalized actions uniform in [-1, 1], each held HELD_STEPS steps (seed 0). The
    gait moves every finger alike, so only these bring fingers together."""
    commands = np.random.default_rng(0).uniform(-1, 1, (-(-steps // HELD_STEPS), dclaw.NUM_JOINTS))
    return np.repeat(commands, HELD_STEPS, axis=0)[:steps].astype(np.float32)


MOTIONS = {"gait": scripted.finger_sweep, "random": random_commands}


def object_trajectories(
    task: str,
    options: PhysicsOptions,
    starts: np.ndarray,
    actions: np.ndarray,
    perturbation: float = 0.0,
    contacts: str = EnvConfig.contacts,
) -> np.ndarray:
    """(starts, steps, object qpos) under `options`, every start driven by the same actions."""
    env = envs.load(task, physics="c", options=options, num_threads=1, image_size=None, contacts=contacts)

    def rollout(start):
        state = env.reset_to(jax.random.key(0), start + perturbation)

        def body(state, action):
            state = env.step(state, action)
            return state, state.physics.qpos[dclaw.NUM_JOINTS :]

        return jax.lax.scan(body, state, jnp.asarray(actions))[1]

    return np.asarray(jax.jit(jax.vmap(rollout))(jnp.asarray(starts)))


def deviation(task: str, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per start and step, how far apart two object trajectories are, in the task's own measure."""
    if task == "valve":
        return np.abs(a[..., 0] - b[..., 0])
    if task == "beads":
        return np.abs(a - b).max(axis=-1)
    yaw_a, yaw_b = (np.asarray(jax.vmap(jax.vmap(free_object.yaw_of))(x[..., 3:7])) for x in (a, b))
    position = np.linalg.norm(a[..., :2] - b[..., :2], axis=-1)
    yaw = np.abs(np.angle(np.exp(1j * (yaw_a - yaw_b))))
    return position / free_object.POSITION_SCALE + yaw / math.pi


def contact_health(
    task: str, options: PhysicsOptions, starts: np.ndarray, actions: np.ndarray, contacts: str = EnvConfig.contacts
) -> dict:
    """Deepest penetration and fastest joint over every substep, with MuJoCo C stepped by hand."""
    env = envs.load(task, physics="c", options=options, image_size=None, contacts=contacts)
    model, data = env.mj_model, mujoco.MjData(env.mj_model)
    deepest, fastest = 0.0, 0.0
    for start in starts:
        mujoco.mj_resetData(model, data)
        data.qpos[:] = np.asarray(env.reset_to(jax.random.key(0), start).physics.qpos)
        for action in actions:
            ctrl, _, _ = dclaw.action_to_ctrl(action, data.qpos[: dclaw.NUM_JOINTS].astype(np.float32))
            data.ctrl[:] = np.asarray(ctrl)
            for _ in range(options.substeps):
                mujoco.mj_step(model, data)
                if data.ncon:
                    deepest = max(deepest, -float(data.contact.dist[: data.ncon].min()))
                fastest = max(fastest, float(np.abs(data.qvel).max()))
    return {"max_penetration_m": deepest, "max_speed": fastest}


def evaluate(
    task: str, options: PhysicsOptions, steps: int, contacts: str = EnvConfig.contacts, motion: str = "gait"
) -> dict:
    starts = envs.TASKS[task].eval_starts
    actions = MOTIONS[motion](steps)
    reference = object_trajectories(task, REFERENCE, starts, actions, contacts=contacts)
    perturbed = object_trajectories(task, REFERENCE, starts, actions, PERTURBATION, contacts)
    candidate = object_trajectories(task, options, starts, actions, contacts=contacts)
    floor = deviation(task, perturbed, reference)
    error = deviation(task, candidate, reference)
    cycle = scripted.PERIOD
    result = {
        "task": task,
        "reference_spread": float(floor.max(axis=1).mean()),
        "deviation": float(error.max(axis=1).mean()),
        "first_cycle_deviation": float(error[:, :cycle].max()),
        "first_cycle_tolerance": FIRST_CYCLE_TOLERANCE[task],
        "object_travel_reference": float(deviation(task, reference[:, -1:], reference[:, :1]).mean()),
        "object_travel_candidate": float(deviation(task, candidate[:, -1:], candidate[:, :1]).mean()),
        **contact_health(task, options, starts, actions, contacts),
    }
    result["passed"] = bool(
        result["deviation"] <= SLACK * result["reference_spread"]
        and result["first_cycle_deviation"] <= result["first_cycle_tolerance"]
        and result["max_penetration_m"] <= MAX_PENETRATION
        and result["max_speed"] <= MAX_SPEED
    )
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--contacts", default=EnvConfig.contacts, choices=CONTACT_SETS, help="the model version")
    parser.add_argument("--motion", default="gait", choices=list(MOTIONS))
    parser.add_argument("--out", help="write the results as JSON here")
    args = parser.parse_args()
    results = [evaluate(task, FAST, args.steps, args.contacts, args.motion) for task in envs.TASKS]
    header = (
        "task",
        "reference_spread",
        "deviation",
        "first_cycle_deviation",
        "first_cycle_tolerance",
        "object_travel_reference",
        "object_travel_candidate",
        "max_penetration_m",
        "max_speed",
        "passed",
    )
    print(f"FAST = {FAST}\nREFERENCE = {REFERENCE}\ncontacts = {args.contacts!r}")
    print(f"{args.steps} control steps of the {args.motion} motion from every evaluation start")
    print(" | ".join(header))
    for r in results:
        print(" | ".join(f"{r[h]:.4f}" if isinstance(r[h], float) else str(r[h]) for h in header))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(
                {
                    "fast": str(FAST),
                    "reference": str(REFERENCE),
                    "contacts": args.contacts,
                    "motion": args.motion,
                    "steps": args.steps,
                    "results": results,
                },
                f,
                indent=2,
            )


if __name__ == "__main__":
    main()
