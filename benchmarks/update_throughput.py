"""Gradient steps per second of each learner at the paper's default sizes, for one seed and for
ten seeds under `jax.vmap`, and N updates inside one `lax.scan` (rolled, and fully unrolled)
against N repeated jitted calls: XLA:CPU runs convolutions inside a rolled loop body much slower.

    python -m benchmarks.update_throughput --out update_throughput.json
    python -m benchmarks.update_throughput --quick --out quick.json   # a 2-core CPU in minutes
    python -m benchmarks.update_throughput --no-scan --out conv.json --cases sac_pixels vice rnd vae

Cases: SAC on pixels (conv encoder trained end to end), on the VAE's latents, on a state vector;
one VICE, RND and VAE step; and the task policy's whole per-step update of R3L (replay sample, VICE
reward, RND step, running scales, SAC step), with the frozen VAE's latents stored in replay (as the
iteration does) and without a VAE; and two parts of that update alone: the VICE reward (classifier
forward on one batch) and the replay sample. Every case with convs
runs once per `--conv-impls` (`Config.conv_impl`) and `--conv-dtypes` (`Config.conv_dtype`), named
e.g. `sac_pixels[lax]` (float32) or `sac_pixels[patches,bfloat16]`, all from the same initial state;
`--cases sac_pixels` selects every variant, `--cases sac_pixels[lax]` one. All numbers of
one run come from one machine, side by side. The JSON is rewritten after every case, so a run cut
short keeps what it measured.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from benchmarks.kernel_profile import format_kernels, top_kernels
from r3l_jax import rnd, sac, vae, vice
from r3l_jax import train_state as ts
from r3l_jax.config import (
    CONV_DTYPES,
    CONV_IMPLS,
    Config,
    ConvDtype,
    ConvImpl,
    ConvSpec,
    latent_obs_spec,
    pixel_obs_spec,
    state_obs_spec,
)
from r3l_jax.networks import example_observation
from r3l_jax.policies import R3L_POLICIES
from r3l_jax.replay import make_replay

STATE_DIM = 32
ROW = "{:36s} {:>9s} {:>9s} {:>9s} {:>9s} {:>9s} {:>10s}"


@dataclasses.dataclass(frozen=True)
class Case:
    name: str
    init: Callable[[jax.Array], tuple[Any, Any]]  # key -> (state, data), jitted
    init_seeds: Callable[[jax.Array], tuple[Any, Any]]  # keys -> (states, data), vmapped and jitted
    step: Callable[[Any, Any, jax.Array], Any]  # (state, data, key) -> state

    @property
    def base_name(self) -> str:
        return self.name.split("[")[0]


def make_case(name: str, init: Callable, step: Callable) -> Case:
    # Jitted: one compile instead of many small eager ones (inits draw many random arrays).
    return Case(name, jax.jit(init), jax.jit(jax.vmap(init)), step)


def random_observation(like, key, batch):
    """Random values shaped and typed as `like` (an ObsSpec, or one step's arrays or shape structs)."""
    if isinstance(like, dict):
        obs = {name: jnp.zeros((batch,) + x.shape, x.dtype) for name, x in like.items()}
    else:
        obs = example_observation(like, (batch,))
    for name in obs:
        key, sub = jax.random.split(key)
        if obs[name].dtype == jnp.uint8:
            obs[name] = jax.random.randint(sub, obs[name].shape, 0, 256).astype(jnp.uint8)
        else:
            obs[name] = jax.random.normal(sub, obs[name].shape)
    return obs


def sac_case(name: str, config: Config) -> Case:
    networks = sac.make_networks(config)
    update = sac.make_update(networks, config)
    batch_size = config.sac.batch_size

    def init(key):
        k_state, k_obs, k_next, k_action = jax.random.split(key, 4)
        batch = {
            "obs": random_observation(config.sac_obs, k_obs, batch_size),
            "next_obs": random_observation(config.sac_obs, k_next, batch_size),
            "action": jax.random.uniform(k_action, (batch_size, config.action_dim), minval=-1, maxval=1),
        }
        return sac.init(networks, config, k_state), batch

    return make_case(name, init, lambda state, batch, key: update(state, batch, jnp.zeros(batch_size), key)[0])


def vice_case(name: str, config: Config) -> Case:
    networks = vice.make_networks(config)
    update = vice.make_update(networks, config)
    n = config.vice.batch_size

    def init(key):
        k_state, k_goal, k_negative = jax.random.split(key, 3)
        observations = [random_observation(config.obs, k, n) for k in (k_goal, k_negative)]
        return vice.init(networks, config, k_state), observations

    return make_case(name, init, lambda state, observations, key: update(state, *observations, key)[0])


def rnd_case(name: str, config: Config) -> Case:
    networks = rnd.make_networks(config)
    update = rnd.make_update(networks, config)

    def init(key):
        k_state, k_obs = jax.random.split(key)
        # The batch a run's predictor trains on: its policy's SAC batch.
        return rnd.init(networks, config, k_state), random_observation(config.rnd_obs, k_obs, config.sac.batch_size)

    return make_case(name, init, lambda state, obs, key: update(state, obs)[0])


def vae_case(name: str, config: Config) -> Case:
    networks = vae.make_networks(config)
    update = vae.make_update(networks, config)

    def init(key):
        k_state, k_obs = jax.random.split(key)
        return vae.init(networks, k_state), random_observation(config.obs, k_obs, config.vae.batch_size)["pixels"]

    return make_case(name, init, lambda state, pixels, key: update(state, pixels, key)[0])


SEGMENT_LENGTH, SEGMENTS = 50, 20


def case_replay(config: Config, with_latent: bool):
    """A replay of 20 segments of 50 steps holding what the iteration stores: pixels and
    proprioception, plus the frozen VAE's latents when SAC reads latents."""
    one_step = jax.tree.map(lambda x: x[0], example_observation(config.obs))
    if with_latent:
        one_step["latent"] = jnp.zeros(config.vae.latent_dim)
    return make_replay(
        one_step,
        {"action": jnp.zeros(config.action_dim)},
        capacity=SEGMENT_LENGTH * SEGMENTS,
        segment_length=SEGMENT_LENGTH,
    )


def filled(replay, key: jax.Array):
    """`replay`'s state, full of random observations (and zero actions)."""
    actions = jax.tree.map(lambda s: jnp.zeros((SEGMENT_LENGTH, 1) + s.shape, s.dtype), replay.transition_spec)
    buffer = replay.init()
    for k in jax.random.split(key, SEGMENTS):
        obs = random_observation(replay.observation_spec, k, SEGMENT_LENGTH + 1)
        buffer = replay.add(buffer, jax.tree.map(lambda x: x[:, None], obs), actions)
    return buffer


def policy_update_case(name: str, config: Config, with_latent: bool) -> Case:
    """R3L's forward policy as the iteration runs it: sample, VICE reward, RND step, scales, SAC
    step (Algorithm 1, k = 0). With `with_latent`, SAC reads the latents stored in replay."""
    networks = ts.make_networks(config, with_vae=False)
    replay = case_replay(config, with_latent)
    task_policy = R3L_POLICIES[0]
    update = ts.make_policy_update(networks, config, replay, task_policy)

    def init(key):
        k_state, k_obs = jax.random.split(key)
        state = ts.make_train_state(networks, config, replay, k_state, policies=(task_policy,), vae_state=None)
        return state.forward.replace(replay=filled(replay, k_obs)), None

    return make_case(name, init, lambda policy, _, key: update(policy, key)[0])


def vice_reward_case(name: str, config: Config) -> Case:
    """The classifier's forward pass on one SAC batch: the VICE part of every policy update."""
    networks = vice.make_networks(config)
    reward = vice.make_reward(networks, config)

    def init(key):
        k_state, k_obs = jax.random.split(key)
        return (vice.init(networks, config, k_state), jnp.zeros(())), random_observation(
            config.obs, k_obs, config.sac.batch_size
        )

    def step(carry, obs, key):
        state, total = carry
        return state, total + jnp.mean(reward(state.params, obs))

    return make_case(name, init, step)


def replay_sample_case(name: str, config: Config) -> Case:
    """One SAC batch drawn from a replay of pixel observations (the gather of every policy update)."""
    replay = case_replay(config, with_latent=False)

    def init(key):
        return (filled(replay, key), jnp.zeros(())), None

    def step(carry, _, key):
        buffer, total = carry
        batch = replay.sample(buffer, key, config.sac.batch_size)
        return buffer, total + sum(jnp.mean(x.astype(jnp.float32)) for x in jax.tree.leaves(batch))

    return make_case(name, init, step)


def variant_label(conv: ConvSpec) -> str:
    return conv.impl if conv.dtype == "float32" else f"{conv.impl},{conv.dtype}"


def conv_variants(name: str, build: Callable[[str, Config], Case], config: Config, convs) -> list[Case]:
    """`build` once per conv spec, named `name[impl]` or `name[impl,dtype]`. All start from the first
    one's init: the variants share their parameters, so every one starts from the same state, and
    the init compiles once."""
    cases = [
        build(f"{name}[{variant_label(conv)}]", dataclasses.replace(config, conv_impl=conv.impl, conv_dtype=conv.dtype))
        for conv in convs
    ]
    return [dataclasses.replace(c, init=cases[0].init, init_seeds=cases[0].init_seeds) for c in cases]


def conv_specs(impls: tuple[ConvImpl, ...], dtypes: tuple[ConvDtype, ...] = ("float32",)) -> tuple[ConvSpec, ...]:
    return tuple(ConvSpec(impl, dtype) for dtype in dtypes for impl in impls)


def make_cases(config: Config, convs: tuple[ConvSpec, ...] = conv_specs(CONV_IMPLS)) -> list[Case]:
    latent = dataclasses.replace(
        config, sac=dataclasses.replace(config.sac, obs=latent_obs_spec(config.vae.latent_dim))
    )
    state_only = dataclasses.replace(config, obs=state_obs_spec(STATE_DIM))

    def policy_update(with_latent):
        return lambda name, config: policy_update_case(name, config, with_latent)

    return [
        *conv_variants("sac_pixels", sac_case, config, convs),
        sac_case("sac_latent", latent),
        sac_case("sac_state", state_only),
        *conv_variants("vice", vice_case, config, convs),
        *conv_variants("vice_reward", vice_reward_case, config, convs),
        *conv_variants("rnd", rnd_case, config, convs),
        *conv_variants("vae", vae_case, config, convs),
        *conv_variants("r3l_forward_update", policy_update(True), latent, convs),
        *conv_variants("r3l_no_vae_forward_update", policy_update(False), config, convs),
        replay_sample_case("replay_sample", config),
    ]


def select(cases: list[Case], names: list[str] | None) -> list[Case]:
    """The cases named, by full name (`sac_pixels[lax]`) or base name (`sac_pixels`: every impl), in
    the order named (a run cut short has the first ones)."""
    if not names:
        return cases
    unknown = set(names) - {c.name for c in cases} - {c.base_name for c in cases}
    if unknown:
        raise SystemExit(f"unknown cases {sorted(unknown)}; known: {[c.name for c in cases]}")
    chosen = [c for name in names for c in cases if name in (c.name, c.base_name)]
    return list({c.name: c for c in chosen}.values())


def chained(step):
    """(state, key), data -> (state, key): one update with a fresh key split from the carried one."""

    def advance(carry, data):
        state, key = carry
        key, sub = jax.random.split(key)
        return step(state, data, sub), key

    return advance


def time_loop(fn, carry, data, calls: int, min_seconds: float) -> tuple[float, float, Any]:
    """(compile + first call seconds, seconds per call, carry): at least `calls` timed calls, and
    more in rounds of `calls` until `min_seconds` have passed; blocks on results."""
    start = time.perf_counter()
    carry = jax.block_until_ready(fn(carry, data))
    first = time.perf_counter() - start
    done, start = 0, time.perf_counter()
    while done == 0 or time.perf_counter() - start < min_seconds:
        for _ in range(calls):
            carry = fn(carry, data)
        jax.block_until_ready(carry)
        done += calls
    return first, (time.perf_counter() - start) / done, carry


def measure(case: Case, *, seeds: int, calls: int, scan_length: int | None, min_seconds: float) -> dict:
    """Time one seed, `seeds` vmapped seeds, and (unless `scan_length` is None) a scan of
    `scan_length` updates, rolled and unrolled. States are donated."""
    advance = chained(case.step)
    key_one, key_many, key_scan = jax.random.split(jax.random.key(0), 3)

    state, data = case.init(key_one)
    step = jax.jit(advance, donate_argnums=0)
    first, per_call, _ = time_loop(step, (state, key_one), data, calls, min_seconds)
    result = {"compile_s": first, "one_seed_steps_per_s": 1.0 / per_call}

    keys = jax.random.split(key_many, seeds)
    states, data = case.init_seeds(keys)
    many = jax.jit(jax.vmap(advance), donate_argnums=0)
    first, per_call, _ = time_loop(many, (states, keys), data, max(1, calls // 2), min_seconds)
    result.update({f"{seeds}_seeds_compile_s": first, f"{seeds}_seeds_seed_steps_per_s": seeds / per_call})
    if scan_length is None:
        return result

    variants = (("scan", 1), ("scan_unrolled", scan_length))
    for (label, unroll), key in zip(variants, jax.random.split(key_scan, len(variants)), strict=True):

        def scanned(carry, data, unroll=unroll):
            return jax.lax.scan(lambda c, _: (advance(c, data), None), carry, length=scan_length, unroll=unroll)[0]

        state, data = case.init(key)
        first, per_call, _ = time_loop(jax.jit(scanned, donate_argnums=0), (state, key), data, 1, min_seconds)
        result.update({f"{label}_compile_s": first, f"{label}_steps_per_s": scan_length / per_call})
    result["scan_length"] = scan_length
    return result


def profile_seeds(case: Case, seeds: int, top: int) -> list[tuple[str, float, float]]:
    """The largest kernels of one call of `seeds` vmapped updates (see `kernel_profile`)."""
    keys = jax.random.split(jax.random.key(1), seeds)
    states, data = case.init_seeds(keys)
    many = jax.jit(jax.vmap(chained(case.step)), donate_argnums=0)
    holder = {"carry": (states, keys)}

    def run():
        holder["carry"] = jax.block_until_ready(many(holder["carry"], data))

    return top_kernels(run, calls=10, top=top)


def write_json(path: str, summary: dict) -> None:
    """Replace `path` whole (a run killed mid-write keeps the previous version)."""
    with open(f"{path}.tmp", "w") as f:
        json.dump(summary, f, indent=2)
    os.replace(f"{path}.tmp", path)


def fmt(x: float | None) -> str:
    if x is None:
        return "-"
    return f"{x:.2f}" if x < 10 else f"{x:.1f}"


def print_versus_first_variant(cases: list[Case], results: dict, seeds: int) -> None:
    """Each conv variant's throughput as a multiple of its case's first variant's, 1 seed and `seeds`
    seeds (the first of `--conv-impls`, in the first of `--conv-dtypes`)."""
    many = f"{seeds}_seeds_seed_steps_per_s"
    first = {}
    for c in cases:
        if c.name != c.base_name and c.name in results:
            first.setdefault(c.base_name, c.name)
    pairs = [(c.name, first[c.base_name]) for c in cases if c.name in results and c.base_name in first]
    pairs = [(name, base) for name, base in pairs if name != base]
    if pairs:
        print(f"\nvs the case's first variant:          {'1 seed':>9s} {f'{seeds} seeds':>9s}")
    for name, base in pairs:
        one_ratio = results[name]["one_seed_steps_per_s"] / results[base]["one_seed_steps_per_s"]
        many_ratio = results[name][many] / results[base][many]
        label = f"{name} / {base.split('[')[1][:-1]}"
        print(f"{label:36s} {fmt(one_ratio):>9s} {fmt(many_ratio):>9s}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="JSON file for the results (rewritten after every case)")
    parser.add_argument("--quick", action="store_true", help="few calls and a short scan (a 2-core CPU)")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--cases", nargs="*", help="subset: full (sac_pixels[lax]) or base (sac_pixels) names")
    parser.add_argument("--conv-impls", nargs="+", default=list(CONV_IMPLS), choices=CONV_IMPLS)
    parser.add_argument("--conv-dtypes", nargs="+", default=["float32"], choices=CONV_DTYPES)
    parser.add_argument("--no-scan", action="store_true", help="skip the scan columns (the unrolled compile is long)")
    parser.add_argument("--min-seconds", type=float, default=1.0, help="timing of each column lasts at least this")
    parser.add_argument("--kernels", type=int, default=0, help="print each case's N largest kernels (seeds vmapped)")
    args = parser.parse_args()
    calls, scan_length = (4, 5) if args.quick else (20, 20)
    config = Config(obs=pixel_obs_spec(32))
    cases = select(make_cases(config, conv_specs(tuple(args.conv_impls), tuple(args.conv_dtypes))), args.cases)
    device = jax.devices()[0]
    print(f"device: {device.device_kind} ({device.platform}), jax {jax.__version__}")
    print(f"at least {calls} calls and {args.min_seconds} s per column; steps/s ({args.seeds} seeds: in aggregate)")
    if not args.no_scan:
        print(f"scan: {scan_length} updates in one lax.scan, rolled and fully unrolled")
    columns = (
        "case",
        "1 seed",
        f"{args.seeds} seeds",
        "x 1 seed",
        f"scan {scan_length}",
        "unrolled",
        "compile s",
    )
    print(ROW.format(*columns))
    results = {}
    summary = {
        "device": device.device_kind,
        "platform": device.platform,
        "jax": jax.__version__,
        "quick": args.quick,
        "calls": calls,
        "min_seconds": args.min_seconds,
        "seeds": args.seeds,
        "scan": not args.no_scan,
        "conv_impls": args.conv_impls,
        "conv_dtypes": args.conv_dtypes,
        "cases": results,
    }
    for case in cases:
        r = results[case.name] = measure(
            case,
            seeds=args.seeds,
            calls=calls,
            scan_length=None if args.no_scan else scan_length,
            min_seconds=args.min_seconds,
        )
        one, many = r["one_seed_steps_per_s"], r[f"{args.seeds}_seeds_seed_steps_per_s"]
        timings = (
            one,
            many,
            many / one,
            r.get("scan_steps_per_s"),
            r.get("scan_unrolled_steps_per_s"),
            r["compile_s"],
        )
        print(ROW.format(case.name, *map(fmt, timings)), flush=True)
        if args.kernels:
            kernels = profile_seeds(case, args.seeds, args.kernels)
            r["kernels"] = [{"name": n, "us_per_call": us, "launches_per_call": c} for n, us, c in kernels]
            print(format_kernels(kernels), flush=True)
        write_json(args.out, summary)
    print_versus_first_variant(cases, results, args.seeds)


if __name__ == "__main__":
    main()
