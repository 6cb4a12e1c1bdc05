"""Every method the paper compares, as rows of one table consumed by one iteration builder, and one
diagnostic beside them (`r3l_state`: R3L's two policies from the true state, which tells a task's
reset-free scheme apart from its learning from pixels).

A method says what the learner observes, which encoder SAC uses, what rewards each policy learns
from, whether a second policy alternates with the task policy, and whether the environment is
reset. `r3l_jax.iteration` builds the program from these fields alone; nothing else branches on a
method's name.

The second policy, where there is one, acts for H steps after every H steps of the task policy:
- R3L's perturbation controller learns from its RND novelty alone (Sec. 5.2, Algorithm 1);
- the reset controller (Sec. 6, after Eysenbach et al. 2018) learns from a VICE classifier of its
  own, trained on examples of a reset state (`envs.Task.reset_goals`), with no novelty term.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Literal


@dataclasses.dataclass(frozen=True)
class PolicyRole:
    """The rewards one policy learns from: r = c_ext * r_ext / s_ext + c_rnd * r_RND / s_RND, with
    the run's weights c_ext and c_rnd (`r3l_jax.policies` joins the two).

    `extrinsic`: 'vice' (the logit of the policy's own goal classifier), 'true' (the task's
    ground-truth reward, the oracle) or 'none'. `goal`: whose goal the extrinsic term names, the
    task's or a reset state's. `rnd`: the policy owns an RND pair and receives its novelty.
    """

    extrinsic: Literal["vice", "true", "none"]
    rnd: bool
    goal: Literal["task", "reset"] = "task"


@dataclasses.dataclass(frozen=True)
class Method:
    name: str
    description: str
    forward: PolicyRole
    second: PolicyRole | None = None
    observation: Literal["pixels", "state"] = "pixels"
    # 'vae': SAC sees the frozen, pretrained beta-VAE's latent mean instead of learning a conv encoder.
    encoder: Literal["conv", "vae"] = "conv"
    # 'episodic': the env is reset to a draw from the task's start distribution before every turn
    # of the task policy (an episode of H steps); 'none': reset-free, the paper's setting.
    resets: Literal["none", "episodic"] = "none"

    def __post_init__(self):
        if self.observation == "state" and self.encoder == "vae":
            raise ValueError(f"{self.name}: the VAE encodes pixels; a state-observation method has none")
        if self.forward.goal != "task":
            raise ValueError(f"{self.name}: the task policy must learn toward the task's goal")
        if not all(role.extrinsic != "none" or role.rnd for role in self.roles):
            raise ValueError(f"{self.name}: every policy needs a reward")

    @property
    def uses_vice(self) -> bool:
        return any(role.extrinsic == "vice" for role in self.roles)

    @property
    def uses_rnd(self) -> bool:
        return any(role.rnd for role in self.roles)

    @property
    def roles(self) -> tuple[PolicyRole, ...]:
        return (self.forward,) if self.second is None else (self.forward, self.second)


VICE_TASK = PolicyRole("vice", rnd=False)
PERTURBATION = PolicyRole("none", rnd=True)

_MAIN = (
    Method(
        "r3l",
        "R3L: VICE + RND bonus task policy, RND perturbation controller, frozen VAE",
        forward=PolicyRole("vice", rnd=True),
        second=PERTURBATION,
        encoder="vae",
    ),
    Method(
        "r3l_no_vae",
        "R3L without the VAE: the conv encoder is trained end to end by SAC",
        forward=PolicyRole("vice", rnd=True),
        second=PERTURBATION,
    ),
    Method("vice", "the vanilla system: SAC from pixels with a VICE reward, reset-free, one policy", VICE_TASK),
    Method("vice_vae", "VICE with the frozen VAE: R3L without the perturbation controller", VICE_TASK, encoder="vae"),
    Method(
        "reset_controller_vae",
        "a reset controller (a second VICE policy toward a reset state) alternating with the task policy",
        forward=VICE_TASK,
        second=PolicyRole("vice", rnd=False, goal="reset"),
        encoder="vae",
    ),
    Method(
        "sac_true", "the oracle: SAC from pixels with the ground-truth reward, reset-free", PolicyRole("true", False)
    ),
)


def _fig4_cell(observation: str, reward: str, resets: str) -> Method:
    reset_words = {"episodic": "with episodic resets", "none": "reset-free"}
    return Method(
        f"sac_{observation}_{reward}_{'resets' if resets == 'episodic' else 'reset_free'}",
        f"Fig. 4 cell: SAC on {observation}, {reward} reward, {reset_words[resets]}",
        PolicyRole(reward, rnd=False),
        observation=observation,
        resets=resets,
    )


FIG4_CELLS = tuple(
    _fig4_cell(*cell) for cell in itertools.product(("state", "pixels"), ("true", "vice"), ("episodic", "none"))
)
# Beside Fig. 4's state cells: with the perturbation controller instead of resets (sac_state_vice_resets)
# or of nothing (sac_state_vice_reset_free).
R3L_STATE = Method(
    "r3l_state",
    "R3L from the true state: the VICE + RND task policy and the RND perturbation controller on the state",
    forward=PolicyRole("vice", rnd=True),
    second=PERTURBATION,
    observation="state",
)
METHODS: dict[str, Method] = {method.name: method for method in _MAIN + FIG4_CELLS + (R3L_STATE,)}
FIG7_METHODS = ("r3l", "vice", "vice_vae", "r3l_no_vae", "reset_controller_vae")


def get(name: str) -> Method:
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; valid methods: {', '.join(METHODS)}")
    return METHODS[name]
