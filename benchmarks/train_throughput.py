"""Env steps/s and gradient steps/s of the whole R3L iteration, one program against a Python loop.

    python -m benchmarks.train_throughput [--seeds 1 10] [--method r3l] [--profile paper] [--cycles 3]
                                          [--conv-impls patches mixed] [--conv-dtypes float32 bfloat16]
                                          [--physics-overlap on off] [--reward-obs pixels latent]
                                          [--variant iteration.learner.sac.batch_size=64 ...]
                                          [--out train_throughput.json]

Columns, measured side by side in one run on the same machine:
  cycle  one jitted program per alternation cycle (lax.scan over the H steps of each turn)
  step   the same pure functions, one jitted program per env step driven from Python: the
         structure of the authors' softlearning loop (sample a step, then train, in Python)
The summary also sets N seeds in one program against the authors' way of running N seeds: one
Python-driven run per seed, one after another (the 1-seed `step` row), by env steps/s summed over
the seeds. And, to say where the time goes, the parts of one env step at the same batch: the
physics alone, the render alone and one update of the task policy (all seeds vmapped). Each
`--conv-impls` (`Config.conv_impl`), `--conv-dtypes` (`Config.conv_dtype`) and `--physics-overlap`
(`IterationConfig.overlap_physics`: the updates run while the C engine steps, or after it),
`--reward-obs` (`IterationConfig.reward_obs`) and `--variant` (any other settings, by their dotted
keys, e.g. a narrower SAC) is measured in turn.
The VAE is freshly initialised rather than pretrained: throughput does not depend on its weights.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

import envs
from experiments import overrides
from experiments.profiles import PROFILES, make_run_config
from r3l_jax import counters, vae, vice
from r3l_jax import iteration as it
from r3l_jax import train_state as ts
from r3l_jax.config import CONV_DTYPES, CONV_IMPLS


def _seconds_per_call(run, calls: int) -> float:
    run()
    start = time.perf_counter()
    for _ in range(calls):
        run()
    return (time.perf_counter() - start) / calls


def _start(config: it.IterationConfig, seeds: int, program: str, mesh: Mesh | None = None):
    iteration = it.make_iteration(dataclasses.replace(config, program=program), seeds, mesh=mesh)
    place = iteration.placement
    vae_state = None
    if config.method_spec.encoder == "vae":
        vae_state = place.per_seed(vae.init(iteration.networks.vae, jax.random.key(1)))
    state = iteration.init(place.seed_keys(0), vae_state)
    image = config.image_size
    goals = it.GoalExamples(
        {"pixels": jnp.zeros((16, image, image, 3), jnp.uint8)}, {"pixels": jnp.zeros((16, image, image, 3), jnp.uint8)}
    )
    return iteration, state, place.everywhere(iteration.classifier_goals(goals, place.first_seed(state.train.vae)))


class _Timed:
    """One built and initialised iteration, ready to time cycle by cycle."""

    def __init__(self, config: it.IterationConfig, seeds: int, program: str, mesh: Mesh | None = None):
        self.iteration, self.state, self.goals = _start(config, seeds, program, mesh)
        self.seeds = seeds
        start = time.perf_counter()
        self.cycle()  # compiles, and fills the replay with a first turn so later cycles all update
        self.first_cycle_s = time.perf_counter() - start
        self.seconds: list[float] = []

    def cycle(self) -> None:
        self.state, metrics = self.iteration.cycle(self.state, self.goals)
        jax.block_until_ready(metrics)

    def timed_cycle(self) -> None:
        start = time.perf_counter()
        self.cycle()
        self.seconds.append(time.perf_counter() - start)

    def grad_steps(self) -> int:
        return counters.to_int(self.iteration.placement.first_seed(self.state.train.grad_steps))

    def row(self) -> dict:
        before = self.grad_steps()
        self.cycle()
        seconds = float(np.median(self.seconds))
        return {
            "program": self.iteration.program,
            "seeds": self.seeds,
            "first_cycle_s": self.first_cycle_s,
            "seconds_per_cycle": seconds,
            "env_steps_per_s_per_seed": self.iteration.env_steps_per_cycle / seconds,
            "grad_steps_per_s_per_seed": (self.grad_steps() - before) / seconds,
        }


def time_iterations(configs: list[it.IterationConfig], seeds: int, program: str, cycles: int, mesh=None) -> list[dict]:
    """Per config, the median seconds per cycle and per-seed rates of `seeds` seeds over `mesh`
    (default: every visible device that fits). The configs' cycles are timed in turn, one cycle
    each per round, so a machine's drifting speed falls on all of them alike."""
    runs = [_Timed(config, seeds, program, mesh) for config in configs]
    for _ in range(cycles):
        for run in runs:
            run.timed_cycle()
    return [run.row() for run in runs]


def time_iteration(config: it.IterationConfig, seeds: int, program: str, cycles: int, mesh: Mesh | None = None) -> dict:
    return time_iterations([config], seeds, program, cycles, mesh)[0]


def _per_seed(fn: Callable) -> Callable:
    return jax.jit(jax.vmap(fn))


def xla_gflop(compiled) -> float | None:
    """The floating-point operations XLA's cost model counts in one call of a compiled program, in
    GFLOP (None where the backend gives no count): against a part's time, how far it runs below the
    machine's peak."""
    costs = compiled.cost_analysis()
    costs = costs[0] if isinstance(costs, list) else costs
    flops = (costs or {}).get("flops")
    return None if flops is None or flops < 0 else flops / 1e9


def dense_matmul_gflops(size: int = 1024, calls: int = 20) -> float:
    """GFLOP/s of one large float32 matmul under XLA on this machine: near the most any part attains."""
    a = jnp.ones((size, size), jnp.float32)
    matmul = jax.jit(jnp.matmul)
    return 2 * size**3 / _seconds_per_call(lambda: jax.block_until_ready(matmul(a, a)), calls) / 1e9


def _classifier_steps_per_env_step(config: it.IterationConfig) -> float:
    """Classifier updates (all of a method's classifiers) per batched env step of the cycle."""
    turns = len(config.policies)
    classifiers = sum(policy.owns_classifier for policy in config.policies)
    trainings = sum(it.trains_classifiers_after(config, turn) for turn in range(turns))
    return config.vice_steps * trainings * classifiers / (config.turn_length * turns)


def time_parts(config: it.IterationConfig, seeds: int, calls: int) -> dict:
    """Milliseconds of each part of one batched env step (all seeds vmapped), each jitted and timed
    alone: the physics, the render, the VAE's encoding of the step's pixels; of the task policy's
    update: the replay sample, the VICE reward, the RND step and the SAC step (and the whole update
    as it runs); and the classifier's training, spread over the env steps it follows. Each learner
    part also gives the GFLOP XLA counts in it."""
    iteration, state, goals = _start(config, seeds, "cycle")
    learner, networks, replay = iteration.learner, iteration.networks, iteration.replay
    env, batch = iteration.env, seeds * config.num_envs
    no_pixels = envs.load(config.task, physics=config.physics, num_envs=batch, image_size=None)
    bare = jax.vmap(no_pixels.reset)(jax.random.split(jax.random.key(1), batch))
    flat = jax.tree.map(lambda x: x.reshape((batch,) + x.shape[2:]), state.env)
    forward, keys = state.train.forward, jax.random.split(jax.random.key(2), seeds)
    updates = ts.make_updates(networks, learner)
    sample = _per_seed(lambda policy, key: replay.sample(policy.replay, key, learner.sac.batch_size))
    samples = sample(forward, keys)

    gflop = {}

    def timed(fn, *args) -> float:
        return 1e3 * _seconds_per_call(lambda: jax.block_until_ready(fn(*args)), calls)

    def timed_learner(name: str, fn, *args) -> float:
        compiled = fn.lower(*args).compile()  # counted and timed: one compile for both
        gflop[name] = xla_gflop(compiled)
        return timed(compiled, *args)

    parts = {
        "physics": timed(jax.jit(jax.vmap(no_pixels.step)), bare, jnp.zeros((batch, env.action_size))),
        "render": timed(jax.jit(jax.vmap(env.render)), flat.physics.qpos),
    }
    if networks.vae is not None:
        encode = _per_seed(lambda vae_state, pixels: vae.encode(networks.vae, vae_state.params, pixels))
        parts["VAE encode"] = timed_learner("VAE encode", encode, state.train.vae, state.env.obs["pixels"])
    parts["replay sample"] = timed(sample, forward, keys)
    if forward.vice is not None:
        reward = vice.make_reward(networks.vice, learner)
        parts["VICE reward"] = timed_learner(
            "VICE reward", _per_seed(lambda p, b: reward(p.vice.params, b["obs"])), forward, samples
        )
    if forward.rnd is not None:
        parts["RND step"] = timed_learner(
            "RND step", _per_seed(lambda p, b: updates.rnd(p.rnd, b["obs"])[0]), forward, samples
        )
    no_reward = jnp.zeros((seeds, learner.sac.batch_size))
    parts["SAC step"] = timed_learner(
        "SAC step", _per_seed(lambda p, b, r, k: updates.sac(p.sac, b, r, k)[0]), forward, samples, no_reward, keys
    )
    if forward.vice is not None:

        def classifier_step(train: ts.TrainState, key: jax.Array):
            policy = train.forward
            return it.classifier_step(
                updates.vice, policy.vice, goals.forward, replay, policy.replay, learner.vice.batch_size, key
            )[0]

        per_env_step = _classifier_steps_per_env_step(config)
        parts["VICE training"] = per_env_step * timed_learner(
            "VICE training", _per_seed(classifier_step), state.train, keys
        )
        if gflop["VICE training"] is not None:
            gflop["VICE training"] *= per_env_step
    update = iteration.parts.policy_updates["forward"]
    # The replay is read, not written: leaving it out of the outputs keeps a copy of it out of the time.
    policy_step = _per_seed(lambda p, k: update(p, k)[0].replace(replay=None))
    return {
        "renderer": env.renderer,
        "ms": parts,
        "gflop": gflop,
        "task_policy_update_ms": timed(policy_step, forward, keys),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="valve")
    parser.add_argument("--method", default="r3l")
    parser.add_argument("--profile", default="paper", choices=PROFILES)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 10])
    parser.add_argument("--programs", nargs="+", default=["cycle", "step"], choices=["cycle", "step"])
    parser.add_argument("--cycles", type=int, default=3, help="timed cycles per cell (the median is reported)")
    parser.add_argument("--replay-capacity", type=int, default=20_000, help="small: throughput does not depend on it")
    parser.add_argument("--conv-impls", nargs="+", default=["patches"], choices=CONV_IMPLS)
    parser.add_argument("--conv-dtypes", nargs="+", default=["float32"], choices=CONV_DTYPES)
    parser.add_argument("--physics-overlap", nargs="+", default=["on"], choices=["on", "off"])
    parser.add_argument(
        "--reward-obs",
        nargs="+",
        choices=["pixels", "latent"],
        help="IterationConfig.reward_obs (default: the profile's)",
    )
    parser.add_argument(
        "--variant",
        action="append",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="another learner, timed beside the profile's: its settings, as experiments.train's --set",
    )
    parser.add_argument("--out")
    args = parser.parse_args()
    if min(args.seeds) < 1 or args.cycles < 1:
        parser.error("--seeds and --cycles must be >= 1")
    config = make_run_config(args.profile, args.task, args.method).iteration
    config = dataclasses.replace(config, replay_capacity=args.replay_capacity)
    settings = [()] + [tuple(variant) for variant in args.variant]
    try:
        for assignments in settings:
            with_settings(config, assignments)
    except ValueError as e:
        parser.error(f"--variant: {e}")
    convs = [
        {
            "conv_impl": impl,
            "conv_dtype": dtype,
            # what the rewards read once the variant's settings apply (they may set it themselves)
            "reward_obs": with_settings(dataclasses.replace(config, reward_obs=reward_obs), assignments).reward_obs,
            "settings": assignments,
        }
        for assignments in settings
        for impl in args.conv_impls
        for dtype in args.conv_dtypes
        for reward_obs in args.reward_obs or [config.reward_obs]
    ]
    variants = [{**conv, "overlap_physics": overlap} for conv in convs for overlap in args.physics_overlap]
    report = {
        "device": str(jax.devices()[0].device_kind),
        "backend": jax.default_backend(),
        "task": args.task,
        "method": args.method,
        "profile": args.profile,
        "rows": [],
    }
    print(f"{report['device']} ({report['backend']}), {args.method} on {args.task}, profile {args.profile}")
    report["dense_matmul_gflops"] = dense_matmul_gflops()
    print(f"a 1024x1024 float32 matmul under XLA here: {report['dense_matmul_gflops']:.1f} GFLOP/s")
    header = f"{'seeds':>5} {'variant':>38} {'program':>8} {'env steps/s/seed':>17} {'grad steps/s/seed':>18}"
    print(f"{header} {'first cycle s':>14}")
    for seeds in args.seeds:
        variant_configs = [with_variant(config, **variant) for variant in variants]
        for program in args.programs:
            for variant, row in zip(variants, time_iterations(variant_configs, seeds, program, args.cycles)):
                report["rows"].append({**variant, **row})
                print(
                    f"{seeds:>5} {variant_name(variant):>38} {program:>8} {row['env_steps_per_s_per_seed']:>17,.1f} "
                    f"{row['grad_steps_per_s_per_seed']:>18,.1f} {row['first_cycle_s']:>14.1f}",
                    flush=True,
                )
        for conv in convs:  # the parts do not depend on the overlap
            cycle_config = with_variant(config, **conv)
            parts = time_parts(cycle_config, seeds, calls=20)
            cycles = [r for r in report["rows"] if r.get("seeds") == seeds and "program" in r and _same_conv(r, conv)]
            report["rows"].append({"seeds": seeds, **conv, "parts": parts})
            for line in parts_lines(cycle_config, seeds, conv, parts, cycles):
                print(line, flush=True)
        if args.out:
            with open(args.out, "w") as f:
                json.dump(report, f, indent=2)
    for line in summary_lines([r for r in report["rows"] if "program" in r]):
        print(line)


def with_variant(
    config: it.IterationConfig,
    conv_impl: str,
    conv_dtype: str,
    reward_obs: str = "pixels",
    overlap_physics: str = "on",
    settings: tuple[str, ...] = (),
) -> it.IterationConfig:
    """`config` with one cell's choices and its `--variant` settings."""
    learner = dataclasses.replace(config.learner, conv_impl=conv_impl, conv_dtype=conv_dtype)
    config = dataclasses.replace(
        config, learner=learner, reward_obs=reward_obs, overlap_physics=overlap_physics == "on"
    )
    return with_settings(config, settings)


def with_settings(config: it.IterationConfig, assignments: tuple[str, ...]) -> it.IterationConfig:
    """`config` with 'iteration.KEY=VALUE' settings, as experiments.train's --set takes them."""
    below = [assignment.removeprefix("iteration.") for assignment in assignments]
    return overrides.with_values(config, overrides.parse_settings(config, below, {}))


def _same_conv(row: dict, conv: dict) -> bool:
    return all(row.get(key) == value for key, value in conv.items())


def conv_name(row: dict) -> str:
    """The cell's convs, what its rewards read and its `--variant` settings."""
    reward_obs = row.get("reward_obs", "pixels")
    name = f"{row['conv_impl']} {row['conv_dtype']}" + ("" if reward_obs == "pixels" else ", rewards on latents")
    settings = (setting.removeprefix("iteration.").removeprefix("learner.") for setting in row.get("settings", ()))
    return name + "".join(f", {setting}" for setting in settings)


def parts_lines(config: it.IterationConfig, seeds: int, conv: dict, parts: dict, cycles: list[dict]) -> list[str]:
    """The parts of one env step, each timed alone (so each pays its own dispatch, and the physics
    its host callback), against each timed cycle's time per env step, where they run together (and
    the physics may hide behind the updates)."""
    ms = parts["ms"]
    listed = ", ".join(f"{name} {value:.2f}" for name, value in ms.items())
    lines = [
        f"{seeds:>5} {conv_name(conv):>38} parts of one env step, ms: {listed} (sum {sum(ms.values()):.2f}); "
        f"the whole task-policy update {parts['task_policy_update_ms']:.2f} (render: {parts['renderer']})"
    ]
    counted = {name: value for name, value in parts.get("gflop", {}).items() if value is not None}
    if counted:
        rates = ", ".join(
            f"{name} {value:.3g} ({value / ms[name] * 1e3:.3g} GFLOP/s)" for name, value in counted.items()
        )
        lines.append(f"{seeds:>5} {conv_name(conv):>38} XLA's count of one env step's learner parts, GFLOP: {rates}")
    steps_per_cycle = config.turn_length * len(config.policies)
    for row in cycles:
        per_step = 1e3 * row["seconds_per_cycle"] / steps_per_cycle
        lines.append(
            f"{seeds:>5} {variant_name(row):>38} {row['program']}: {per_step:.2f} ms per env step in the cycle"
        )
    return lines


def variant_name(row: dict) -> str:
    return f"{conv_name(row)}, overlap {row['overlap_physics']}"


def summary_lines(rows: list[dict]) -> list[str]:
    """The one program against the Python-driven loop at each seed count; the seeds vmapped in one
    program against the authors' structure: one Python-driven run per seed, one after another,
    compared by env steps/s summed over the seeds; and the physics overlapped with the updates
    against run before them."""
    by = {(r["seeds"], variant_name(r), r["program"]): r["env_steps_per_s_per_seed"] for r in rows}
    lines = []
    for row in rows:
        if row["overlap_physics"] == "on":
            off = (row["seeds"], variant_name({**row, "overlap_physics": "off"}), row["program"])
            if off in by:
                lines.append(
                    f"{row['seeds']} seed(s), {conv_name(row)} convs, {row['program']}: the physics overlapped "
                    f"with the updates is {row['env_steps_per_s_per_seed'] / by[off]:.2f}x the physics before them"
                )
    for seeds, variant, program in by:
        if program == "cycle" and (seeds, variant, "step") in by:
            ratio = by[seeds, variant, "cycle"] / by[seeds, variant, "step"]
            lines.append(f"{seeds} seed(s), {variant}: one program is {ratio:.2f}x the Python-driven loop")
        if program == "cycle" and seeds > 1 and (1, variant, "step") in by:
            ratio = seeds * by[seeds, variant, "cycle"] / by[1, variant, "step"]
            lines.append(
                f"{seeds} seeds in one program, {variant}: {ratio:.2f}x the env steps/s of {seeds} Python-driven "
                "runs of one seed each, run one after another (the authors' structure)"
            )
    return lines


if __name__ == "__main__":
    main()
