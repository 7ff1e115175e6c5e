"""Local differential privacy for rate reports (an option beyond the paper).

Each RV perturbs its observed rate before sending it: the Laplace mechanism
with sensitivity 1 (a rate lies in [0, 1], so any change of what the RV sees
moves it by at most 1) and scale ``1 / epsilon``, then clips to [0, 1]
(post-processing keeps the guarantee). Each report is ``epsilon``-LDP with
respect to the whole neighbourhood the RV observed; reports of later steps
spend further budget (sequential composition).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["laplace_rates"]


def laplace_rates(key: jax.Array, rate: jnp.ndarray, epsilon: float | jnp.ndarray) -> jnp.ndarray:
    """``(R,) float32`` rates with Laplace(1/epsilon) noise, clipped to [0, 1].

    Args:
      key: PRNG key.
      rate: ``(R,) float32`` exact rates in [0, 1].
      epsilon: privacy budget per report (> 0, traced).
    """
    noise = jax.random.laplace(key, rate.shape, dtype=jnp.float32) / epsilon
    return jnp.clip(rate + noise, 0.0, 1.0)
