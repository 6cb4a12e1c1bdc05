"""The control period a robot's loop keeps: each step's start and work, recorded cheaply, their
statistics against the period the clock should keep, and the real-time priority that keeps it.

A step's period is the wall time between its start and the next step's start; its work is the
wall time from its start until it waits for the next one. `period_statistics` is the one
definition of the deviation figures that the actor reports (`experiments.robot_actor`) and the
twin's benchmark (`benchmarks.twin_period`) measures.
"""

from __future__ import annotations

import os

import numpy as np

from envs.robot.protocol import PERIOD, Clock

# A step is late when its period lasts longer than the target by more than this: the deviation
# the actor is meant to keep within at the 99th percentile.
LATE_BY = 0.005


def wall_period(clock: Clock) -> float | None:
    """The wall seconds a control period of `clock` lasts, or None for an unpaced clock."""
    speed = getattr(clock, "speed", None)
    return None if speed is None else PERIOD / speed


def _summary_ms(seconds: np.ndarray) -> dict | None:
    if seconds.size == 0:
        return None
    median, p99 = np.percentile(seconds, [50, 99]) * 1000
    return {"median": float(median), "p99": float(p99), "max": float(seconds.max() * 1000)}


def period_statistics(starts: np.ndarray, work: np.ndarray, target: float | None) -> dict:
    """Of a loop's step `starts` and each step's `work` (wall seconds): the periods between
    consecutive starts (`steps`: how many, one fewer than the starts), their absolute deviation
    from the `target` period and how many periods were late (longer than it by over `LATE_BY`),
    all in milliseconds. For an unpaced loop (`target` None) the periods alone."""
    starts, work = np.asarray(starts, np.float64), np.asarray(work, np.float64)
    periods = np.diff(starts)
    statistics = {
        "steps": int(periods.size),
        "target_period_ms": None if target is None else target * 1000,
        "period_ms": _summary_ms(periods),
        "step_work_ms": _summary_ms(work),
    }
    if target is not None:
        statistics["period_deviation_ms"] = _summary_ms(np.abs(periods - target))
        statistics["late_steps"] = int(np.sum(periods > target + LATE_BY))
        statistics["late_by_ms"] = LATE_BY * 1000
    return statistics


def period_summary(statistics: dict) -> str:
    """One line of `period_statistics`."""
    steps, deviation = statistics["steps"], statistics.get("period_deviation_ms")
    if deviation is None:
        return f"{steps} control steps (unpaced)"
    return (
        f"{steps} control steps, deviation from the {statistics['target_period_ms']:g} ms period: median "
        f"{deviation['median']:.2f} ms, p99 {deviation['p99']:.2f} ms, max {deviation['max']:.1f} ms; "
        f"{statistics['late_steps']} late by over {statistics['late_by_ms']:g} ms"
    )


class StepTimes:
    """Each step's start and work (wall seconds), in arrays that double when full, so that a step
    records two floats and nothing else."""

    def __init__(self, capacity: int = 4096):
        self.starts = np.empty(capacity)
        self.work = np.full(capacity, np.nan)  # NaN: the step had not finished its work
        self.count = 0

    def start(self, now: float) -> None:
        if self.count == self.starts.size:
            self.starts = np.concatenate([self.starts, np.empty(self.count)])
            self.work = np.concatenate([self.work, np.full(self.count, np.nan)])
        self.starts[self.count] = now
        self.count += 1

    def worked(self, now: float) -> None:
        """The step started last has done its work and waits for the next."""
        self.work[self.count - 1] = now - self.starts[self.count - 1]

    def statistics(self, target: float | None) -> dict:
        work = self.work[: self.count]
        return period_statistics(self.starts[: self.count], work[~np.isnan(work)], target)


def take_realtime_priority(priority: int) -> str | None:
    """Run the calling thread (alone: threads it starts later and child processes do not inherit
    it) under SCHED_FIFO at `priority`, 1-99; None, or why the system refused (no CAP_SYS_NICE
    and no rtprio limit, or no such policy on this platform)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except (AttributeError, OSError) as error:
        return str(error) or type(error).__name__
    return None


def thread_scheduling() -> str:
    """The calling thread's scheduling: "SCHED_FIFO <priority>", or "ordinary"."""
    getscheduler = getattr(os, "sched_getscheduler", None)
    if getscheduler is None or getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0) != os.SCHED_FIFO:
        return "ordinary"
    return f"SCHED_FIFO {os.sched_getparam(0).sched_priority}"
