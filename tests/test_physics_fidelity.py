"""The environments' physics resolution moves objects as the authors' reference resolution does."""

import pytest

import envs
from benchmarks.physics_fidelity import evaluate
from envs.scene import FAST


@pytest.mark.parametrize("task", list(envs.TASKS))
def test_fast_physics_tracks_the_reference(task):
    result = evaluate(task, FAST, steps=60)
    assert result["max_penetration_m"] <= 0.003, result
    assert result["passed"], result
