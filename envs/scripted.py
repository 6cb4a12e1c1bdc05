"""A scripted finger gait: lower the fingertips, sweep them sideways, lift, sweep back.

Repeated, it ratchets the valve round, drags beads along the rod and pushes the free object, so it
serves as the reference motion for physics checks, tests and demos.
"""

from __future__ import annotations

import numpy as np

from envs import dclaw

PERIOD = 20
_SWEEP = 0.28  # normalized J0 command; x pi/2 is just under the servo's 0.45 rad ctrlrange
_LIFTED = np.array([-1.0, 2.0 / 3.0])  # J1, J2 normalized: the reset pose, tips up and out
_LOWERED = np.array([0.0, 0.0])  # straight fingers, tips down among the prongs or beads


def finger_sweep(num_steps: int, direction: float = 1.0) -> np.ndarray:
    """(num_steps, 9) normalized actions of the gait; `direction` -1 sweeps the other way."""
    phase = np.arange(num_steps) % PERIOD
    quarter = PERIOD // 4
    lowered = (phase >= quarter) & (phase < 3 * quarter)
    swept = phase >= 2 * quarter
    j0 = np.where(swept, _SWEEP, -_SWEEP) * direction
    flexion = np.where(lowered[:, None], _LOWERED, _LIFTED)
    per_finger = np.concatenate([j0[:, None], flexion], axis=1)
    return np.tile(per_finger, (1, len(dclaw.FINGERS))).astype(np.float32)
