"""Env steps/s of the whole R3L iteration against the number of devices, at a fixed number of seeds per device.

    python -m benchmarks.scaling [--devices 1 2 4 8] [--seeds-per-device 2] [--method r3l] [--profile paper]
                                 [--cycles 3] [--out scaling.json]

Each row trains `devices x seeds_per_device` seeds on the first `devices` devices (`r3l_jax.sharding`:
every device runs the cycle on its own seeds), timed per cycle after a first call that compiles and
fills the replay with one turn (`benchmarks.train_throughput.time_iteration`). Columns: env steps/s of
all seeds together, per device, and the efficiency against one device (1.0: linear scaling). Device
counts above the visible ones are skipped. On a CPU, `XLA_FLAGS=--xla_force_host_platform_device_count=8`
splits the host into 8 devices that share its cores: that shows the program runs, not how it scales.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import jax

from benchmarks.train_throughput import time_iteration
from experiments.profiles import PROFILES, make_run_config
from r3l_jax import iteration as it
from r3l_jax import sharding

WIDTHS = (7, 5, 12, 11, 10, 14)


def time_devices(config: it.IterationConfig, devices: int, seeds_per_device: int, cycles: int) -> dict:
    seeds = devices * seeds_per_device
    row = time_iteration(config, seeds, "cycle", cycles, mesh=sharding.seed_mesh(seeds, jax.devices()[:devices]))
    env_steps_per_s = row["env_steps_per_s_per_seed"] * seeds
    return {
        "devices": devices,
        "seeds": seeds,
        "seconds_per_cycle": row["seconds_per_cycle"],
        "env_steps_per_s": env_steps_per_s,
        "env_steps_per_s_per_device": env_steps_per_s / devices,
        "first_cycle_s": row["first_cycle_s"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="valve")
    parser.add_argument("--method", default="r3l")
    parser.add_argument("--profile", default="paper", choices=PROFILES)
    parser.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4, 8])
    parser.add_argument("--seeds-per-device", type=int, default=2)
    parser.add_argument("--cycles", type=int, default=3, help="timed cycles per row")
    parser.add_argument("--replay-capacity", type=int, default=20_000, help="small: throughput does not depend on it")
    parser.add_argument("--out")
    args = parser.parse_args()
    if min(args.devices) < 1 or args.seeds_per_device < 1 or args.cycles < 1:
        parser.error("--devices, --seeds-per-device and --cycles must be >= 1")
    available = jax.device_count()
    counts = sorted({d for d in args.devices if d <= available})
    if not counts:
        parser.error(f"only {available} device(s) visible")
    config = make_run_config(args.profile, args.task, args.method).iteration
    config = dataclasses.replace(config, replay_capacity=args.replay_capacity)
    report = {
        "device": str(jax.devices()[0].device_kind),
        "backend": jax.default_backend(),
        "visible_devices": available,
        "task": args.task,
        "method": args.method,
        "profile": args.profile,
        "seeds_per_device": args.seeds_per_device,
        "skipped_devices": sorted({d for d in args.devices if d > available}),
        "rows": [],
    }
    print(
        f"{report['device']} ({report['backend']}, {available} visible), {args.method} on {args.task}, "
        f"profile {args.profile}, {args.seeds_per_device} seed(s) per device"
    )
    if report["skipped_devices"]:
        print(f"skipped (not visible): {report['skipped_devices']} devices")
    header = ("devices", "seeds", "env steps/s", "per device", "efficiency", "first cycle s")
    print(" ".join(f"{name:>{width}}" for name, width in zip(header, WIDTHS)))
    one_device = None  # per-device rate on one device, the efficiency's reference (counts are ascending)
    for devices in counts:
        row = time_devices(config, devices, args.seeds_per_device, args.cycles)
        if devices == 1:
            one_device = row["env_steps_per_s_per_device"]
        row["efficiency"] = None if one_device is None else row["env_steps_per_s_per_device"] / one_device
        report["rows"].append(row)
        efficiency = "-" if row["efficiency"] is None else f"{row['efficiency']:.2f}"
        cells = (
            devices,
            row["seeds"],
            f"{row['env_steps_per_s']:,.1f}",
            f"{row['env_steps_per_s_per_device']:,.1f}",
            efficiency,
            f"{row['first_cycle_s']:.1f}",
        )
        print(" ".join(f"{cell:>{width}}" for cell, width in zip(cells, WIDTHS)), flush=True)
        if args.out:
            with open(args.out, "w") as f:
                json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
