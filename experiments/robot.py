"""Learn on a robot, or its digital twin: an actor process that owns the hand and a learner process.

    python -m experiments.robot --twin valve --latency-ms 30 --speed 5 --out runs/twin
    python -m experiments.robot --dclaw /dev/ttyUSB0 --camera 0 --goal-images DIR --out runs/real
    python -m experiments.robot --camera 0 --capture-goals 20 --goal-images DIR   # photos of success

By default (`--role both`) this process is the actor (`experiments.robot_actor`) and starts the
learner (`experiments.robot_learner`) as a second process on the same run directory; on two hosts,
run `--role learner` beside the GPU and `--role actor` beside the hand, with `--transitions` and
`--params` the learner's `tcp://` endpoints (it binds them, the actor connects). The learner stops
after `--env-steps` transitions; the actor, then or on Ctrl-C, SIGTERM or the stop file
`<out>/STOP`, parks the hand. A learner started again on the same `--out` resumes from its
checkpoint. Without `--goal-images` the twin's classifier learns from simulated goal examples.

On a twin, the learner evaluates the task policy in the task's simulator every `--eval-every`
transitions, as `experiments.train` evaluates a simulated run, into `<out>/metrics.jsonl` and
`metrics.csv` (`eval/measure`, `eval/success`, step = transitions held), and
`experiments.compare_runs` puts that curve beside a simulated run's. A D'Claw has no simulator of
its scene, so no evaluation.

The actor's control loop runs at real-time priority (`--realtime-priority`, SCHED_FIFO 10 by
default; without the privilege it warns and runs at ordinary priority) and records the period it
keeps in `<out>/actor_period.json` (`envs.robot.timing`: median, p99 and max deviation from 100 ms,
late steps, each step's work, the safety events), every minute (`--period-report-every` steps) and
when it stops.

A port or camera that cannot be opened, a goal folder without a usable image, or a latency or speed
the clock cannot keep ends with one line naming it and exit status 2, before the hand moves.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import subprocess
import sys
import time
from pathlib import Path

from PIL import Image

import envs
from envs import goals as goal_data
from envs.robot import (
    OpenCVCamera,
    RobotError,
    RobotStopped,
    SafeRobot,
    SafetyConfig,
    TwinConfig,
    joint_limits,
    make_twin,
    open_dclaw,
    stop_on_signals,
)
from envs.robot.protocol import PERIOD
from envs.robot.timing import period_summary, take_realtime_priority
from experiments import train as sim_train
from experiments.profiles import EVALUATIONS_PER_RUN, PROFILES, RunConfig, evaluation_interval, make_run_config
from experiments.robot_actor import Actor, ActorSettings, write_period_report
from experiments.robot_learner import (
    Learner,
    LearnerError,
    LearnerSettings,
    Parts,
    check_method,
    make_parts,
    run_learner,
)
from r3l_jax import methods, transport
from r3l_jax.run_log import show_messages

logger = logging.getLogger("r3l_jax")
STOP_FILE = "STOP"
PERIOD_FILE = "actor_period.json"
# The actor's control loop runs under SCHED_FIFO at this priority, twin and hardware alike: at
# ordinary priority it waits for a core behind every busy thread of the machine (the learner's
# XLA threads, other processes), so that on a loaded machine its steps start late by whole
# scheduler slices; a real-time thread is woken when its step is due. Low among real-time
# priorities, below the kernel's interrupt threads.
DEFAULT_REALTIME_PRIORITY = 10
# Goal photos are saved at the largest image size, so one folder serves every profile.
CAPTURE_SIZE = 64


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    robot = parser.add_mutually_exclusive_group()
    robot.add_argument("--twin", choices=list(envs.TASKS), help="the task's digital twin")
    robot.add_argument("--dclaw", metavar="PORT", help="the D'Claw's serial port, e.g. /dev/ttyUSB0")
    parser.add_argument("--camera", help="the D'Claw's camera: a device index or a video file or stream")
    parser.add_argument("--task", choices=list(envs.TASKS), default="valve", help="the D'Claw's task (default valve)")
    parser.add_argument("--crop", type=float, nargs=4, metavar=("L", "T", "R", "B"), help="camera crop, fractions")
    parser.add_argument("--goal-images", help="a folder of goal photos (required with --dclaw)")
    parser.add_argument(
        "--capture-goals", type=int, metavar="N", help="save N camera frames into --goal-images, then exit"
    )
    parser.add_argument("--capture-every", type=float, default=1.0, help="seconds between captured frames")
    parser.add_argument("--out", help="run directory of the learner's checkpoints (required but with --capture-goals)")
    parser.add_argument("--method", choices=list(methods.METHODS), default="r3l")
    parser.add_argument("--profile", choices=("auto",) + PROFILES, default="auto")
    parser.add_argument("--env-steps", type=int, help="transitions the learner takes (default: the profile's)")
    parser.add_argument("--updates-per-transition", type=int, default=1, help="K: gradient steps per transition")
    parser.add_argument("--checkpoint-every", type=int, default=500, help="transitions between checkpoints")
    parser.add_argument(
        "--eval-every",
        type=int,
        metavar="N",
        help="on a twin, transitions between evaluations of the task policy in the task's simulator, "
        f"rounded down to whole cycles as experiments.train does (default: {EVALUATIONS_PER_RUN} evaluations "
        "per run, as there); refused with --dclaw",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--latency-ms", type=float, default=0.0, help="the twin's action latency")
    parser.add_argument("--observation-latency-ms", type=float, default=0.0, help="the twin's observation latency")
    parser.add_argument("--pixel-noise", type=float, default=0.0, help="the twin's camera noise (0..255 levels)")
    parser.add_argument("--speed", type=float, default=1.0, help="the twin's pace, times real time")
    parser.add_argument("--role", choices=("both", "actor", "learner"), default="both")
    parser.add_argument("--transitions", help="transitions endpoint (default ipc://<out>/transitions)")
    parser.add_argument("--params", help="parameters endpoint (default ipc://<out>/params)")
    parser.add_argument("--actor-steps", type=int, help="stop the actor after this many control steps")
    parser.add_argument(
        "--period-report-every",
        type=int,
        default=ActorSettings.report_every,
        metavar="N",
        help=f"control steps between the actor's writes of <out>/{PERIOD_FILE} (default {ActorSettings.report_every})",
    )
    parser.add_argument(
        "--realtime-priority",
        type=int,
        default=DEFAULT_REALTIME_PRIORITY,
        metavar="N",
        help="the actor's control loop's SCHED_FIFO priority, 1-99, 0 for ordinary scheduling (default "
        f"{DEFAULT_REALTIME_PRIORITY}; without the privilege it warns and runs at ordinary priority)",
    )
    args = parser.parse_args(argv)
    if args.twin is None and args.dclaw is None and (args.capture_goals is None or args.camera is None):
        parser.error("give --twin TASK or --dclaw PORT (or --camera with --capture-goals)")
    if args.capture_goals is None:
        if args.out is None:
            parser.error("--out is required")
    elif args.goal_images is None:
        parser.error("--capture-goals needs --goal-images, the folder to save into")
    if args.dclaw is not None and args.capture_goals is None and args.goal_images is None:
        parser.error("--dclaw needs --goal-images: a real robot's reward comes from photos of success")
    if not 0 <= args.realtime_priority <= 99:
        parser.error("--realtime-priority must lie in 0..99")
    for name in (
        "env_steps",
        "updates_per_transition",
        "checkpoint_every",
        "actor_steps",
        "period_report_every",
        "capture_goals",
    ):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    args.out = None if args.out is None else Path(args.out).absolute()
    return args


def check_evaluation(args: argparse.Namespace) -> None:
    """LearnerError for an `--eval-every` that cannot be kept, before anything is built."""
    if args.eval_every is None:
        return
    if args.dclaw is not None:
        raise LearnerError("--eval-every evaluates in the task's simulator, which has no copy of a D'Claw's scene")
    if args.eval_every < 1:
        raise LearnerError(f"--eval-every must be >= 1, got {args.eval_every}")


def run_config(args: argparse.Namespace) -> RunConfig:
    task = args.twin or args.task
    config = make_run_config(
        sim_train.resolve_profile(args.profile), task, args.method, updates_per_step=args.updates_per_transition
    )
    # The evaluation interval as `experiments.train` sets it, so both runs evaluate at the same steps.
    eval_every = args.eval_every or (evaluation_interval(args.env_steps) if args.env_steps else config.eval_every)
    return dataclasses.replace(
        config, seed=args.seed, env_steps=args.env_steps or config.env_steps, eval_every=eval_every
    )


def twin_eval_every(args: argparse.Namespace, config: RunConfig) -> int | None:
    """The learner's transitions between evaluations in the simulator: a simulated run's, on a twin;
    None with a D'Claw."""
    return None if args.dclaw is not None else sim_train.evaluation_every(config)


def twin_config(args: argparse.Namespace) -> TwinConfig:
    return TwinConfig(
        action_latency=args.latency_ms / 1000,
        observation_latency=args.observation_latency_ms / 1000,
        pixel_noise=args.pixel_noise,
        seed=args.seed,
    )


def endpoints(args: argparse.Namespace) -> tuple[str, str]:
    return (args.transitions or f"ipc://{args.out}/transitions", args.params or f"ipc://{args.out}/params")


def open_robot(args: argparse.Namespace, image_size: int):
    """The twin or the D'Claw with its camera; RobotError, before anything moves, if it cannot be used."""
    if args.twin is not None:
        return make_twin(args.twin, twin_config(args), speed=args.speed, image_size=image_size)
    if args.speed != 1.0 or args.latency_ms or args.observation_latency_ms or args.pixel_noise:
        raise RobotError("--speed, --latency-ms and --pixel-noise are settings of the twin, not of a D'Claw")
    if args.camera is None:
        raise RobotError("--dclaw needs --camera, its frames")
    camera = OpenCVCamera(camera_source(args.camera), image_size, args.crop)
    try:
        return open_dclaw(args.dclaw, camera=camera)
    except Exception:
        camera.close()
        raise


def camera_source(source: str) -> int | str:
    """A device index ("0") as OpenCV wants it, anything else as a file or stream."""
    return int(source) if source.isdigit() else source


def capture_goals(args: argparse.Namespace) -> list[Path]:
    """`--capture-goals` frames, `--capture-every` seconds apart, saved as PNGs into `--goal-images`."""
    folder = Path(args.goal_images)
    folder.mkdir(parents=True, exist_ok=True)
    if args.twin is not None:
        # Unpaced: a photo needs no clock, and the twin's start is all it shows.
        twin = make_twin(args.twin, twin_config(args), speed=None, image_size=CAPTURE_SIZE)
        grab, close = twin.grab_frame, twin.close
    else:
        camera = OpenCVCamera(camera_source(args.camera), CAPTURE_SIZE, args.crop)
        grab, close = camera.grab, camera.close
    stamp, paths = time.strftime("%Y%m%d-%H%M%S"), []
    try:
        while len(paths) < args.capture_goals:
            frame = grab()
            if frame is not None:
                paths.append(folder / f"goal_{stamp}_{len(paths):03d}.png")
                Image.fromarray(frame).save(paths[-1])
                print(f"saved {paths[-1]}", flush=True)
            time.sleep(args.capture_every)
    finally:
        close()
    return paths


def learner_main(args: argparse.Namespace, parts: Parts) -> None:
    config = parts.config
    photos = (
        None if args.goal_images is None else goal_data.load_goal_images(args.goal_images, config.iteration.image_size)
    )
    sim_train.check_directory(args.out)
    stopped: list[int] = []
    for number in (signal.SIGINT, signal.SIGTERM):
        signal.signal(number, lambda signum, _frame: stopped.append(signum))
    with sim_train.held(args.out):
        resumed = any((args.out / "checkpoints").glob("[0-9]*"))
        goals = sim_train.goal_examples(args.out, config, photos, resumed, progress=False)
        link = transport.LearnerLink(*endpoints(args))
        try:
            settings = LearnerSettings(checkpoint_every=args.checkpoint_every, eval_every=twin_eval_every(args, config))
            learner = Learner(parts, args.out, goals, link, settings)
            run_learner(learner, config.env_steps, lambda: bool(stopped))
        finally:
            link.close()


def actor_main(args: argparse.Namespace, parts: Parts, robot, done=lambda: False) -> None:
    """Act until `--actor-steps`, `done()`, or a stop parks the hand; the hand is parked at the end,
    and the control period kept is in `<out>/actor_period.json`."""
    args.out.mkdir(parents=True, exist_ok=True)
    hand = SafeRobot(robot, joint_limits(_model(args, robot)), SafetyConfig(stop_file=str(args.out / STOP_FILE)))
    watchdog = hand.start_watchdog(poll=PERIOD / 10)
    stop_on_signals(hand)
    link = transport.ActorLink(*endpoints(args))
    period_file, actor = args.out / PERIOD_FILE, None
    settings = ActorSettings(seed=args.seed, period_file=period_file, report_every=args.period_report_every)
    try:
        actor = Actor(parts, hand, link, settings)
        # The control thread alone, and only now: the threads started before keep ordinary priority
        # (ZeroMQ's, which can abort when started from a real-time thread; XLA's; the watchdog's),
        # as does the learner, started before.
        refused = args.realtime_priority and take_realtime_priority(args.realtime_priority)
        if refused:
            logger.warning(
                "actor: the control loop runs at ordinary priority, late on a busy machine: SCHED_FIFO %d was "
                "refused (%s); allow it with CAP_SYS_NICE or an rtprio limit, or pass --realtime-priority 0",
                args.realtime_priority,
                refused,
            )
        while not done() and (args.actor_steps is None or actor.steps < args.actor_steps):
            if not actor.step():  # no policy yet: the watchdog holds the hand, and parks it on a stop
                hand.raise_if_parked()
                time.sleep(PERIOD / 2)
        hand.request_stop("the actor's run ended")
        hand.check()
    except RobotStopped as stop:
        logger.info("actor: %s", stop)
    finally:
        watchdog.set()
        link.close()
        robot.close()
        if actor is not None:
            report = actor.period_report()
            write_period_report(period_file, report)
            logger.info("actor: %s; %s", period_summary(report), period_file)


def _model(args: argparse.Namespace, robot):
    """The MuJoCo model whose joint limits bound the targets: the twin's own, or the task's for a D'Claw."""
    return robot.env.mj_model if args.twin is not None else envs.load(args.task, physics="c").mj_model


def both_main(argv: list[str], args: argparse.Namespace, parts: Parts, robot) -> int:
    learner = subprocess.Popen([sys.executable, "-m", "experiments.robot", *argv, "--role", "learner"])
    try:
        actor_main(args, parts, robot, done=lambda: learner.poll() is not None)
    finally:
        if learner.poll() is None:
            learner.send_signal(signal.SIGTERM)  # it checkpoints and exits
        learner.wait()
    return learner.returncode


def main(argv=None) -> int:
    show_messages()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    try:
        check_evaluation(args)
        if args.capture_goals is not None:
            capture_goals(args)
            return 0
        config = run_config(args)
        if args.twin is not None:
            twin_config(args)  # a latency the twin's ticks cannot keep, before anything is built
        if args.goal_images is not None:
            goal_data.load_goal_images(args.goal_images, config.iteration.image_size)
        check_method(config.iteration)
        if args.role == "learner":
            learner_main(args, make_parts(config))
            return 0
        robot = open_robot(args, config.iteration.image_size)
        parts = make_parts(config)
        if args.role == "actor":
            actor_main(args, parts, robot)
            return 0
        return both_main(argv, args, parts, robot)
    except (RobotError, LearnerError, transport.TransportError, goal_data.GoalImageError, sim_train.RunError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
