"""Stop/Go reward ``r = lambda_L * r_L + p_c`` (Wang et al. 2023).

``r_L = +w`` for Go and ``-w`` for Stop, where ``w`` in [0, 1] is the
normalised average waiting time of the ego's direction in the observation the
action was chosen on (``ego_direction_wait(obs)``, at decision time);
``p_c = -conflict_penalty`` for a Go that conflicts with a vehicle already
cleared into the junction (the coordination mechanism overrides it), else 0.
Pure and elementwise: any leading shape broadcasts.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["STOP", "GO", "REWARDS", "local_reward", "pressure_reward", "conflict_penalty", "reward"]

REWARDS = ("paper", "pressure")

STOP, GO = 0, 1  # action indices


def local_reward(action: jax.Array, wait_norm: jax.Array) -> jax.Array:
    """``r_L``: ``+w`` for Go, ``-w`` for Stop. ``action`` int (0 Stop, 1 Go), ``wait_norm`` in [0, 1]."""
    w = jnp.asarray(wait_norm, jnp.float32)
    return jnp.where(jnp.asarray(action) == GO, w, -w)


def pressure_reward(action: jax.Array, wait_norm: jax.Array, conflict_wait_norm: jax.Array) -> jax.Array:
    """An alternative ``r_L`` (not the paper's): ``+(w - w_c)`` for Go, ``-(w - w_c)`` for Stop.

    ``w_c`` is the longest normalised wait among the directions that conflict
    with the ego's, so a Stop pays off when a conflicting direction has waited
    longer (the RV yields to it) and a Go when the ego's own direction has.
    """
    d = jnp.asarray(wait_norm, jnp.float32) - jnp.asarray(conflict_wait_norm, jnp.float32)
    return jnp.where(jnp.asarray(action) == GO, d, -d)


def conflict_penalty(action: jax.Array, conflicted: jax.Array, *, penalty: float | jax.Array = 1.0) -> jax.Array:
    """``p_c``: ``-penalty`` where a Go conflicts (``conflicted`` bool), else 0."""
    bad = (jnp.asarray(action) == GO) & jnp.asarray(conflicted, bool)
    return jnp.where(bad, -jnp.asarray(penalty, jnp.float32), 0.0)


def reward(
    action: jax.Array, wait_norm: jax.Array, conflicted: jax.Array, *, lambda_l: float | jax.Array = 1.0,
    penalty: float | jax.Array = 1.0,
) -> jax.Array:
    """``lambda_L * r_L + p_c``, float32 of the broadcast shape.

    ``lambda_l`` and ``penalty`` may be traced (vmap over them for sweeps).
    """
    return jnp.asarray(lambda_l, jnp.float32) * local_reward(action, wait_norm) + conflict_penalty(
        action, conflicted, penalty=penalty
    )
