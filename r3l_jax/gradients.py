"""The one gradient step every learner takes, and the non-finite check every update reports."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax


def gradient_step(
    loss_fn: Callable[..., tuple[jax.Array, Any]],
    optimizer: optax.GradientTransformation,
    params: Any,
    opt_state: optax.OptState,
    *args: Any,
) -> tuple[Any, optax.OptState, jax.Array, Any]:
    """Differentiate `loss_fn(params, *args) -> (loss, aux)` w.r.t. `params` only; one optimizer step.

    Differentiating each loss with respect to its own parameters alone is what keeps, e.g., the
    critic loss from moving the actor (softlearning#60).
    """
    (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, *args)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss, aux


def any_nonfinite(tree: Any) -> jax.Array:
    """True if any floating leaf of `tree` holds a NaN or an infinity (integer leaves never do)."""
    flags = [
        jnp.any(~jnp.isfinite(leaf))
        for leaf in jax.tree.leaves(tree)
        if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating)
    ]
    return jnp.any(jnp.stack(flags)) if flags else jnp.array(False)
