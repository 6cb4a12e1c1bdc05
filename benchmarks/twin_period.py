"""The control period an actor keeps on the digital twin, paced by the wall clock.

    python -m benchmarks.twin_period [--task valve] [--seconds 60] [--speed 1] [--out twin_period.json]

Each control step reads the joints, grabs a frame and sends a random action through the safety
layer (`envs.robot.SafeRobot`, its watchdog thread polling), then sleeps until the next step is
due; the period is the wall time between the starts of two steps, against 100 ms / speed. The twin
renders at the task's image size and 4x4 rays a pixel, and simulates the ticks that have elapsed
when it is called, as it does for an actor. The result records the machine's load and its busiest
other processes, since it is shared.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

from envs.robot import SafeRobot, TwinConfig, joint_limits, make_twin
from envs.robot.protocol import PERIOD


def busiest_processes(count: int = 8) -> list[str]:
    """The names and CPU shares of the machine's busiest processes, from `ps`."""
    lines = subprocess.run(["ps", "-eo", "pcpu,comm", "--sort=-pcpu"], capture_output=True, text=True).stdout
    return [" ".join(line.split()) for line in lines.splitlines()[1 : count + 1]]


def run(task: str, seconds: float, speed: float, seed: int = 0) -> dict:
    twin = make_twin(task, TwinConfig(seed=seed), speed=speed)
    hand = SafeRobot(twin, joint_limits(twin.env.mj_model))
    rng = np.random.default_rng(seed)
    hand.act(np.zeros(9, np.float32))  # compiles the action pipeline before the clock starts
    watchdog = hand.start_watchdog(poll=PERIOD / 4 / speed)
    steps = round(seconds / PERIOD)
    starts, busy = np.empty(steps), np.empty(steps)
    start = twin.clock.now()
    for k in range(steps):
        twin.clock.sleep_until(start + k * PERIOD)
        starts[k] = time.perf_counter()
        twin.read_joints()
        twin.grab_frame()
        hand.act(rng.uniform(-1, 1, 9).astype(np.float32))
        busy[k] = time.perf_counter() - starts[k]
    watchdog.set()
    deviation_ms = np.abs(np.diff(starts) - PERIOD / speed) * 1000
    return {
        "task": task,
        "speed": speed,
        "steps": steps,
        "target_period_ms": PERIOD / speed * 1000,
        "period_deviation_ms": {
            "median": float(np.median(deviation_ms)),
            "p99": float(np.percentile(deviation_ms, 99)),
            "max": float(deviation_ms.max()),
        },
        "step_work_ms": {"median": float(np.median(busy) * 1000), "p99": float(np.percentile(busy, 99) * 1000)},
        "safety_events": len(hand.events),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="valve")
    parser.add_argument("--seconds", type=float, default=60.0, help="robot seconds of control steps")
    parser.add_argument("--speed", type=float, default=1.0)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    load_before = os.getloadavg()
    others = busiest_processes()
    result = run(args.task, args.seconds, args.speed)
    result.update(
        command="python -m benchmarks.twin_period " + " ".join(sys.argv[1:] if argv is None else argv),
        machine={"platform": platform.platform(), "cpus": os.cpu_count()},
        load_average_before=load_before,
        load_average_after=os.getloadavg(),
        busiest_processes_at_start=others,
    )
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
