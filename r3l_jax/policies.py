"""What each policy of a run is: one frozen spec per policy, from the method's row and the run's weights.

`methods` keeps the paper's table (which reward terms each policy of a method has) and
`iteration.IterationConfig` the weights a run puts on them; `policy_specs` joins the two once, and
the train state, the iteration and the robot's learner read the result.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Literal

from r3l_jax import methods

# The train state's slot of each policy, in the order they act: the task policy pi_0, then the
# second policy pi_1 (R3L's perturbation controller or a reset controller, whichever the method has).
SLOTS = ("forward", "second")

# Logged metric names keep the prefix the second policy's metrics were first logged under: a run
# resumed with this code continues the same series in metrics.jsonl, metrics.csv and TensorBoard,
# and old runs read column for column like new ones.
METRICS_PREFIXES = {"forward": "forward", "second": "perturb"}


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """One policy: r = extrinsic_weight * r_ext / s_ext + rnd_weight * r_RND / s_RND (Algorithm 1).

    `extrinsic`: where r_ext comes from: 'vice' (the logit of the policy's own classifier, trained
    toward `goal`, the task's or a reset state's), 'true' (the task's reward, stored in the replay)
    or 'none'. The weights are the run's c_ext and c_RND on the terms the method gives the policy,
    0 for a term it lacks. `owns_rnd`: the policy holds an RND pair, trained whatever its weight.
    """

    name: str  # its slot in the train state (`SLOTS`)
    metrics_prefix: str
    extrinsic: Literal["vice", "true", "none"]
    goal: Literal["task", "reset"]
    extrinsic_weight: float
    owns_rnd: bool
    rnd_weight: float

    @property
    def owns_classifier(self) -> bool:
        return self.extrinsic == "vice"


def policy_specs(
    method: methods.Method, extrinsic_weights: Sequence[float], rnd_weights: Sequence[float]
) -> tuple[PolicySpec, ...]:
    """The method's policies in acting order, each with the run's (c_ext, c_RND) of its position:
    a term the method does not give a policy stays off at any weight."""
    return tuple(
        PolicySpec(
            name=slot,
            metrics_prefix=METRICS_PREFIXES[slot],
            extrinsic=role.extrinsic,
            goal=role.goal,
            extrinsic_weight=0.0 if role.extrinsic == "none" else float(extrinsic),
            owns_rnd=role.rnd,
            rnd_weight=float(rnd) if role.rnd else 0.0,
        )
        for slot, role, extrinsic, rnd in zip(SLOTS, method.roles, extrinsic_weights, rnd_weights)
    )


# R3L's learners at the authors' weights: the train state's default.
R3L_POLICIES = policy_specs(methods.get("r3l"), (1.0, 1.0), (1.0, 1.0))
