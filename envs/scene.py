"""Assembling a task's MJCF: physics options, the claw, the task's objects and its contact pairs."""

from __future__ import annotations

import dataclasses
import math

import mujoco

from envs import dclaw


@dataclasses.dataclass(frozen=True)
class PhysicsOptions:
    """How finely one 0.1 s control step is simulated, and how stiff contacts are.

    `REFERENCE` is the authors' resolution (0.0025 s x 40 substeps, Newton with 50 iterations,
    elliptic cones, condim 4). `FAST` is what the environments run. `benchmarks/physics_fidelity.py`
    measured the choice: every timestep of 0.005 s or more turned the valve 25-65 % further per
    gait cycle than the reference, whatever the solver settings, and 4 solver iterations let the
    free object drift from the reference within one gait cycle; 8 iterations at 0.0025 s track the
    reference to within its own sensitivity to a 1 mm start perturbation on all three tasks.

    Contacts use a 5 ms time constant instead of MuJoCo's default 20 ms in both: with the default,
    a fingertip driven by its servo sank 3-4 mm into the prongs and beads.
    """

    timestep: float
    substeps: int
    iterations: int
    ls_iterations: int
    tolerance: float
    condim: int = 4
    cone: str = "elliptic"
    contact_timeconst: float = 0.005

    def __post_init__(self):
        period = self.timestep * self.substeps
        if abs(period - dclaw.CONTROL_PERIOD) > 1e-9:
            raise ValueError(f"timestep x substeps must be {dclaw.CONTROL_PERIOD} s, got {period} s")
        if self.contact_timeconst < 2 * self.timestep:
            raise ValueError("contact_timeconst must be at least twice the timestep, or MuJoCo overrides it")


REFERENCE = PhysicsOptions(timestep=0.0025, substeps=40, iterations=50, ls_iterations=50, tolerance=1e-10)
FAST = PhysicsOptions(timestep=0.0025, substeps=40, iterations=8, ls_iterations=16, tolerance=1e-8)


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """What a task adds to the claw: bodies in the world, and the geom pairs that may touch.

    `pairs` are the object's: the fingers against it, and it against the world. `obstacle_pairs`
    are the fingers against the world's fixed geoms they can reach (walls, bead stops).
    """

    mount_pos: tuple[float, float, float]
    mount_yaw: float
    world_xml: str
    pairs: tuple[tuple[str, str], ...]
    obstacle_pairs: tuple[tuple[str, str], ...] = ()


# Which contacts a model has, the model versions that results name (`EnvConfig.contacts`):
# - "claw": the claw collides like the real one: its fingers also collide with each other and with
#   the walls and bead stops, as in the authors' model, where the floor, the walls and the object
#   collide with everything (facts sections 2.2, 2.3).
# - "object": the fingers touch the task's object only and pass through each other and the arena;
#   the model of every run made before the claw collided, kept so that those runs resume and reproduce.
CONTACT_SETS = ("claw", "object")


def check_contacts(contacts: str) -> None:
    if contacts not in CONTACT_SETS:
        raise ValueError(f"unknown contact set {contacts!r}; choose one of {CONTACT_SETS}")


def contact_pairs(spec: SceneSpec, contacts: str) -> tuple[tuple[str, str], ...]:
    """The geom pairs of the contact set `contacts` (see `CONTACT_SETS`)."""
    check_contacts(contacts)
    if contacts == "object":
        return spec.pairs
    return spec.pairs + dclaw.finger_pairs() + spec.obstacle_pairs


PRONG_COLOURS = ("0.85 0.15 0.15 1", "0.15 0.7 0.2 1", "0.15 0.3 0.85 1")  # red, green, blue: the yaw shows


def prong_names(prefix: str) -> tuple[str, ...]:
    return tuple(f"{prefix}_prong{i}" for i in range(3))


def three_prongs(prefix: str, radius: float, half_length: float, height: float, extra: str = "") -> str:
    """Three horizontal capsules 120 degrees apart, each centred 3.8 cm out from the body's axis at
    `height`, coloured red, green and blue; `extra` is added to each geom's attributes."""
    geoms = []
    for i, (name, colour) in enumerate(zip(prong_names(prefix), PRONG_COLOURS)):
        c, s = math.cos(2 * math.pi * i / 3), math.sin(2 * math.pi * i / 3)
        geoms.append(
            f'<geom name="{name}" type="capsule" size="{radius} {half_length}" '
            f'pos="{0.038 * c:.5f} {0.038 * s:.5f} {height}" zaxis="{c:.5f} {s:.5f} 0" '
            f'friction="0.2 0.005 0.0001" rgba="{colour}" {extra}/>'
        )
    return "".join(geoms)


def claw_object_pairs(object_geoms: tuple[str, ...]) -> tuple[tuple[str, str], ...]:
    return tuple((c, o) for c in dclaw.collision_geoms() for o in object_geoms)


def fingertip_pairs(obstacle_geoms: tuple[str, ...]) -> tuple[tuple[str, str], ...]:
    """Each fingertip against each of `obstacle_geoms`: low obstacles that only the tips reach."""
    return tuple((f"{f}_tip", o) for f in dclaw.FINGERS for o in obstacle_geoms)


def scene_xml(spec: SceneSpec, options: PhysicsOptions) -> str:
    claw_body, actuators = dclaw.claw_xml(spec.mount_pos, spec.mount_yaw)
    return f"""
<mujoco model="dclaw">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{options.timestep}" iterations="{options.iterations}"
          ls_iterations="{options.ls_iterations}" tolerance="{options.tolerance}"
          solver="Newton" cone="{options.cone}" jacobian="dense"/>
  <default>
    <geom contype="0" conaffinity="0"/>
    <joint damping="0.1" armature="0.001"/>
  </default>
  <visual><global offwidth="256" offheight="256"/></visual>
  <worldbody>
    <light directional="true" pos="0 0 1" dir="0 0 -1"/>{claw_body}{spec.world_xml}
  </worldbody>
  <actuator>
    {actuators}
  </actuator>
</mujoco>"""


def build_model(spec: SceneSpec, options: PhysicsOptions, contacts: str = "claw") -> mujoco.MjModel:
    """Compiles the scene; every contact comes from an explicit pair of the contact set `contacts`.

    An explicit pair does not inherit its geoms' friction in MuJoCo, so each pair gets the
    element-wise maximum of its two geoms' coefficients, MuJoCo's own rule for contacts it finds.
    """
    mj_spec = mujoco.MjSpec.from_string(scene_xml(spec, options))
    pairs = contact_pairs(spec, contacts)
    missing = sorted({name for pair in pairs for name in pair if mj_spec.geom(name) is None})
    if missing:
        raise ValueError(f"contact pairs name geoms the scene does not have: {', '.join(missing)}")
    for a, b in pairs:
        fa, fb = mj_spec.geom(a).friction, mj_spec.geom(b).friction
        slide, torsion, roll = (max(x, y) for x, y in zip(fa, fb))
        mj_spec.add_pair(
            geomname1=a,
            geomname2=b,
            condim=options.condim,
            friction=[slide, slide, torsion, roll, roll],
            solref=[options.contact_timeconst, 1.0],
        )
    return mj_spec.compile()
