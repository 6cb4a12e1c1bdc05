"""The control period an actor keeps on the digital twin, paced by the wall clock.

    python -m benchmarks.twin_period [--task valve] [--seconds 60] [--speed 1] [--out twin_period.json]
    python -m benchmarks.twin_period --with-learner --seconds 600 --out period.json -- --latency-ms 30

Each control step reads the joints, grabs a frame and sends a random action through the safety
layer (`envs.robot.SafeRobot`, its watchdog thread polling), then sleeps until the next step is
due; the period is the wall time between the starts of two steps, against 100 ms / speed. The twin
renders at the task's image size and 4x4 rays a pixel, and simulates the ticks that have elapsed
when it is called, as it does for an actor.

`--with-learner` measures the real thing instead: `python -m experiments.robot --twin TASK` (the
arguments after `--` added), an actor and a learner training beside it, for `--seconds` of
control steps from the first one the actor takes, and reports the actor's own record
(`<out>/actor_period.json`). The learner first makes its VAE's images and pretrains it, unless
`--run-dir` names a run directory it resumes from. Both results record the machine's load and
its busiest processes, since it is shared.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from envs.robot import SafeRobot, TwinConfig, joint_limits, make_twin
from envs.robot.protocol import PERIOD
from envs.robot.timing import period_statistics
from experiments.robot import PERIOD_FILE

LOOK_EVERY = 10.0  # seconds between looks at the busiest processes while experiments.robot runs


def busiest_processes(count: int = 8, width: int = 160) -> list[str]:
    """The CPU shares and command lines (the program's name, not its path; the first `width`
    characters) of the machine's busiest processes, from `ps`: a share is a process's CPU time over
    its life."""
    lines = subprocess.run(["ps", "-eo", "pcpu,args", "--sort=-pcpu"], capture_output=True, text=True).stdout
    busiest = []
    for line in lines.splitlines()[1 : count + 1]:
        share, program, *arguments = line.split()
        busiest.append(" ".join([share, os.path.basename(program), *arguments])[:width])
    return busiest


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
    statistics = period_statistics(starts, busy, PERIOD / speed)
    return {"task": task, "speed": speed, **statistics, "safety_events": len(hand.events)}


def run_with_learner(task: str, seconds: float, speed: float, run_dir: Path, robot_args: list[str]) -> dict:
    """`experiments.robot` on the twin of `task` for `seconds` of control steps: its actor's record,
    and the machine's busiest processes at most `LOOK_EVERY` seconds before it ended."""
    command = [sys.executable, "-m", "experiments.robot", "--twin", task, "--speed", str(speed)]
    command += ["--out", str(run_dir), "--actor-steps", str(round(seconds / PERIOD)), *robot_args]
    process, during = subprocess.Popen(command), []
    # The learner prepares first (its VAE, its programs), so the look kept is the last one before
    # the run ended, with the actor and the learner at work.
    while process.poll() is None:
        during = busiest_processes()
        try:
            process.wait(timeout=LOOK_EVERY)
        except subprocess.TimeoutExpired:
            pass
    if process.returncode != 0:
        raise SystemExit(f"experiments.robot ended with status {process.returncode}")
    report = json.loads((run_dir / PERIOD_FILE).read_text())
    return {"task": task, "speed": speed, **report, "busiest_processes_before_the_end": during}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="valve")
    parser.add_argument("--seconds", type=float, default=60.0, help="robot seconds of control steps")
    parser.add_argument("--speed", type=float, default=1.0)
    parser.add_argument("--out", default=None)
    parser.add_argument("--with-learner", action="store_true", help="time experiments.robot's actor, learner beside")
    parser.add_argument("--run-dir", help="with --with-learner: the run directory (default: a fresh one, removed)")
    parser.add_argument("robot_args", nargs="*", help="with --with-learner, after --: more experiments.robot arguments")
    args = parser.parse_args(argv)
    if args.robot_args and not args.with_learner:
        parser.error("arguments for experiments.robot need --with-learner")
    load_before = os.getloadavg()
    others = busiest_processes()
    if not args.with_learner:
        result = run(args.task, args.seconds, args.speed)
    elif args.run_dir is not None:
        result = run_with_learner(args.task, args.seconds, args.speed, Path(args.run_dir), args.robot_args)
    else:
        run_dir = Path(tempfile.mkdtemp(prefix="twin_period_"))
        try:
            result = run_with_learner(args.task, args.seconds, args.speed, run_dir, args.robot_args)
        finally:
            shutil.rmtree(run_dir, ignore_errors=True)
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
