"""A 2-D point mass that must reach a random target: a pure-JAX task small enough to show, on a CPU
in seconds, that `r3l_jax.sac` learns.

Observation {'state': (position, target)}, action in [-1, 1]^2 moves the mass by 0.2 * action per
step, reward = -distance to the target. Each episode is one replay segment of `horizon` steps.

    python -m experiments.point_mass --iterations 150
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import jax
import jax.numpy as jnp

from r3l_jax import sac
from r3l_jax.config import Config, state_obs_spec
from r3l_jax.replay import make_replay

STEP_SIZE = 0.2


def reset(key: jax.Array) -> jax.Array:
    """State = (position, target), both uniform in [-1, 1]^2."""
    return jax.random.uniform(key, (4,), minval=-1.0, maxval=1.0)


def step(state: jax.Array, action: jax.Array) -> tuple[jax.Array, jax.Array]:
    position = jnp.clip(state[:2] + STEP_SIZE * jnp.clip(action, -1.0, 1.0), -1.5, 1.5)
    new_state = jnp.concatenate([position, state[2:]])
    return new_state, -jnp.linalg.norm(position - state[2:])


def observe(state: jax.Array) -> dict:
    return {"state": state}


def point_mass_config(hidden: tuple[int, ...] = (64, 64), batch_size: int = 128) -> Config:
    base = Config(obs=state_obs_spec(4), action_dim=2)
    return dataclasses.replace(base, sac=dataclasses.replace(base.sac, hidden=hidden, batch_size=batch_size))


def make_train(
    config: Config,
    *,
    num_envs: int = 16,
    horizon: int = 20,
    updates_per_episode: int = 20,
    capacity: int = 32_000,
):
    """`train(key, iterations) -> final distance per iteration` (deterministic policy, fresh episodes).

    Each iteration: one episode of `num_envs` envs with the stochastic policy (uniform actions in
    the first iteration), added to the replay as one segment, then `updates_per_episode` SAC updates.
    The whole run is one jitted scan.
    """
    networks = sac.make_networks(config)
    update = sac.make_update(networks, config)
    replay = make_replay(
        observe(jnp.zeros(4)),
        {"action": jnp.zeros(2), "reward": jnp.zeros(())},
        capacity=capacity,
        segment_length=horizon,
        num_envs=num_envs,
    )

    def rollout(sac_state, key, explore):
        key_reset, key_act = jax.random.split(key)
        states = jax.vmap(reset)(jax.random.split(key_reset, num_envs))

        def env_step(states, key):
            obs = jax.vmap(observe)(states)
            policy_action = sac.act(networks, sac_state, obs, key, deterministic=explore is None)
            uniform = jax.random.uniform(key, policy_action.shape, minval=-1.0, maxval=1.0)
            action = policy_action if explore is None else jnp.where(explore, uniform, policy_action)
            new_states, reward = jax.vmap(step)(states, action)
            return new_states, (obs, {"action": action, "reward": reward})

        final, (obs, transitions) = jax.lax.scan(env_step, states, jax.random.split(key_act, horizon))
        observations = jax.tree.map(lambda o, f: jnp.concatenate([o, f[None]]), obs, jax.vmap(observe)(final))
        return observations, transitions, jnp.linalg.norm(final[:, :2] - final[:, 2:], axis=-1)

    def iteration(carry, xs):
        sac_state, buffer = carry
        key, first = xs
        key_collect, key_update, key_eval = jax.random.split(key, 3)
        observations, transitions, _ = rollout(sac_state, key_collect, explore=first)
        buffer = replay.add(buffer, observations, transitions)

        def gradient_step(sac_state, key):
            key_sample, key_sac = jax.random.split(key)
            batch = replay.sample(buffer, key_sample, config.sac.batch_size)
            return update(sac_state, batch, batch["reward"], key_sac)

        sac_state, metrics = jax.lax.scan(gradient_step, sac_state, jax.random.split(key_update, updates_per_episode))
        _, _, final_distance = rollout(sac_state, key_eval, explore=None)
        return (sac_state, buffer), {
            "eval/final_distance": jnp.mean(final_distance),
            **jax.tree.map(jnp.mean, metrics),
        }

    def train(key: jax.Array, iterations: int) -> dict:
        key_init, key_run = jax.random.split(key)
        carry = (sac.init(networks, config, key_init), replay.init())
        first = jnp.arange(iterations) == 0
        _, curve = jax.lax.scan(iteration, carry, (jax.random.split(key_run, iterations), first))
        return curve

    return jax.jit(train, static_argnums=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--iterations", type=int, default=150)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    curve = make_train(point_mass_config())(jax.random.key(args.seed), args.iterations)
    distances = [round(float(d), 3) for d in curve["eval/final_distance"]]
    print(json.dumps({"final_distance_every_10": distances[::10], "last": distances[-1]}))


if __name__ == "__main__":
    main()
