"""A D'Claw task as a pure, unbatched, reset-free environment.

`reset(key)` gives the training start, `reset_to(key, object_state)` an evaluation start, and
`step(state, action)` one 0.1 s control step; `step` never resets. Batching is `jax.vmap` at the
caller. Observations hold only what a robot has on board: `pixels` from the task's camera,
`claw_qpos` and `last_action`; the object's state goes to `metrics`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from mujoco import mjx

from envs import dclaw, physics
from envs.render import choose_renderer, make_renderer
from envs.scene import FAST, PhysicsOptions, build_model, check_contacts
from envs.task import Task


@struct.dataclass
class PhysicsState:
    qpos: jax.Array
    qvel: jax.Array


@struct.dataclass
class State:
    physics: PhysicsState
    obs: dict[str, jax.Array]
    reward: jax.Array
    metrics: dict[str, jax.Array]
    info: dict[str, jax.Array]


@struct.dataclass
class LaunchedStep:
    """A control step whose physics is under way (`Env.launch_step`); `Env.finish_step` completes it."""

    physics: Any  # the engine's handle, see `envs.physics.Physics`
    action: jax.Array  # the action as applied (non-finite entries zeroed)
    non_finite: jax.Array
    info: dict[str, jax.Array]


IMAGE_SIZES = (None, 16, 32, 64)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """What `envs.load(name, **overrides)` may override.

    physics: "mjx", "c" or "auto" (picks by device and `num_envs`, see `envs.physics`).
    num_envs: how many copies the caller will vmap; only `auto` reads it.
    options: the physics resolution (`envs.scene.FAST` unless you pass another PhysicsOptions).
    num_threads: host threads of the C engine (default: all cores).
    image_size: side of the square `pixels` observation (16, 32 or 64), or None for no pixels.
    supersample: rays per pixel side, box-filtered (4: 128x128 rays for 32x32, as the authors did).
    renderer: "xla", "tiles" or "auto" (the tiles on a GPU where they fit, see `envs.render.choose_renderer`).
    contacts: the model version, "claw" (the fingers collide with each other and the arena too) or
        "object" (the fingers touch only the object, as every run made before the claw collided); see
        `envs.scene.CONTACT_SETS`.
    """

    physics: str = "auto"
    num_envs: int = 1
    options: PhysicsOptions = FAST
    num_threads: int | None = None
    image_size: int | None = 32
    supersample: int = 4
    renderer: str = "auto"
    contacts: str = "claw"

    def __post_init__(self):
        check_contacts(self.contacts)
        physics.choose_engine(self.physics, self.num_envs, "cpu")  # validates the name
        choose_renderer(self.renderer, 32, 4, "cpu")  # validates the name
        if self.num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {self.num_envs}")
        if not isinstance(self.options, PhysicsOptions):
            raise TypeError(f"options must be an envs.scene.PhysicsOptions, got {type(self.options).__name__}")
        if self.image_size not in IMAGE_SIZES:
            raise ValueError(f"image_size must be one of {IMAGE_SIZES}, got {self.image_size!r}")
        if self.supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {self.supersample}")


class Env:
    action_size = dclaw.NUM_JOINTS

    def __init__(self, task: Task, config: EnvConfig = EnvConfig()):
        self.task, self.config = task, config
        self.mj_model = build_model(task.scene, config.options, config.contacts)
        self.engine, self._physics = physics.make_physics(
            self.mj_model, config.options.substeps, config.physics, config.num_envs, config.num_threads
        )
        self.eval_starts = task.eval_starts
        self._kinematics_model = mjx.put_model(self.mj_model)
        # One jitted function per env: its trace (MJX's kinematics, long to trace) is cached for every
        # later call with the same shapes, inside any transformation.
        self.geom_poses = jax.jit(self._geom_poses)
        self._render, self.renderer = None, None
        if config.image_size is not None:
            self.renderer = choose_renderer(config.renderer, config.image_size, config.supersample)
            self._render = make_renderer(
                self.mj_model, task.camera, config.image_size, config.supersample, impl=self.renderer
            )

    @property
    def name(self) -> str:
        return self.task.name

    def reset(self, key: jax.Array) -> State:
        """The training start: the claw in its reset pose, the object at its default pose."""
        return self.reset_to(key, jnp.asarray(self.task.initial_object_state))

    def reset_to(self, key: jax.Array, object_state: jax.Array) -> State:
        """The claw in its reset pose, at rest, and the object at `object_state` (a row of eval_starts)."""
        object_state = jnp.asarray(object_state, jnp.float32)
        if object_state.shape != (self.task.object_state_size,):
            raise ValueError(
                f"{self.name}: object_state must have shape ({self.task.object_state_size},), got {object_state.shape}"
            )
        qpos = jnp.concatenate([jnp.asarray(dclaw.RESET_POSE), self.task.object_qpos(object_state)])
        qvel = jnp.zeros(self.mj_model.nv, jnp.float32)
        zero_action = jnp.zeros(self.action_size, jnp.float32)
        info = {"rng": key, "steps": jnp.zeros((), jnp.int32)}
        return self._state(PhysicsState(qpos, qvel), zero_action, jnp.zeros((), bool), info)

    def step(self, state: State, action: jax.Array) -> State:
        """One control step (0.1 s). Never resets: reset-free learning is the default."""
        begun = self._begin(state, action, self._physics.step)
        return self._finish(begun, begun.physics)

    def launch_step(self, state: State, action: jax.Array) -> LaunchedStep:
        """The first half of `step`: the C engine steps on host threads until `finish_step`, so
        device work placed between the two halves overlaps the physics."""
        return self._begin(state, action, self._physics.launch)

    def finish_step(self, launched: LaunchedStep, after: Any = ()) -> State:
        """The second half of `step`: the new physics state, its observation and measures.

        The collection waits for the arrays `after` (ignored otherwise): work they depend on runs
        before it, while the C engine steps.
        """
        return self._finish(launched, self._physics.collect(launched.physics, after))

    def _begin(self, state: State, action: jax.Array, run_physics) -> LaunchedStep:
        """The action's controls handed to `run_physics`, whose result goes in `physics`."""
        self._check_action(action)
        action = jnp.asarray(action, jnp.float32)  # also drops a weak type, which would retrace the next call
        qpos = state.physics.qpos
        ctrl, clean_action, non_finite = dclaw.action_to_ctrl(action, qpos[: dclaw.NUM_JOINTS])
        handle = run_physics(qpos, state.physics.qvel, ctrl)
        return LaunchedStep(handle, clean_action, non_finite, {**state.info, "steps": state.info["steps"] + 1})

    def _finish(self, begun: LaunchedStep, qpos_qvel: tuple[jax.Array, jax.Array]) -> State:
        return self._state(PhysicsState(*qpos_qvel), begun.action, begun.non_finite, begun.info)

    def step_launched(self, launched: LaunchedStep) -> jax.Array:
        """A True scalar that exists only once `launched` has started: work that reads it runs after
        the launch."""
        return self._physics.launched(launched.physics)

    def _check_action(self, action: jax.Array) -> None:
        if not hasattr(action, "shape") or action.shape != (self.action_size,):
            raise ValueError(
                f"{self.name}: action must have shape ({self.action_size},) (vmap the env for batches), "
                f"got {getattr(action, 'shape', type(action).__name__)}"
            )
        if not jnp.issubdtype(action.dtype, jnp.floating):
            raise TypeError(f"{self.name}: action must be a float array in [-1, 1], got dtype {action.dtype}")

    def _state(self, phys: PhysicsState, last_action, non_finite, info) -> State:
        claw_qpos = phys.qpos[: dclaw.NUM_JOINTS]
        object_qpos = phys.qpos[dclaw.NUM_JOINTS :]
        measures = self.task.measures(object_qpos)
        state_obs = jnp.concatenate([claw_qpos, last_action, self.task.state_features(object_qpos)])
        metrics = {
            **measures,
            "state_obs": state_obs,
            "nan_action": non_finite,
            "physics_diverged": ~(jnp.all(jnp.isfinite(phys.qpos)) & jnp.all(jnp.isfinite(phys.qvel))),
        }
        obs = {"claw_qpos": claw_qpos, "last_action": last_action}
        if self._render is not None:
            obs["pixels"] = self.render(phys.qpos)
        return State(physics=phys, obs=obs, reward=measures["true_reward"], metrics=metrics, info=info)

    def _geom_poses(self, qpos: jax.Array) -> tuple[jax.Array, jax.Array]:
        """World positions (ngeom, 3) and orientations (ngeom, 3, 3) of every geom at `qpos`."""
        data = mjx.kinematics(self._kinematics_model, mjx.make_data(self._kinematics_model).replace(qpos=qpos))
        return data.geom_xpos, data.geom_xmat

    def render(self, qpos: jax.Array) -> jax.Array:
        """uint8 (image_size, image_size, 3): the task's camera view of the state `qpos`."""
        return self._render(*self.geom_poses(qpos))

    @property
    def state_obs_size(self) -> int:
        return jax.eval_shape(self.reset, jax.random.key(0)).metrics["state_obs"].shape[0]


def reset_fingers(env: Env, states: State, steps: int) -> State:
    """`steps` control steps commanding the claw's reset pose to a batch of envs (leading axis);
    the object is left where it is, as the authors' reset-free envs did at every handover."""
    reset_action = jnp.broadcast_to(jnp.asarray(dclaw.RESET_ACTION), states.obs["last_action"].shape)
    step = jax.vmap(env.step)
    return jax.lax.fori_loop(0, steps, lambda _, s: step(s, reset_action), states)
