"""Forecast error metrics: MAE, RMSE, MAPE, masked and per horizon step.

Every metric takes an optional boolean ``mask`` (True = counts) broadcast to
the shape of ``pred``. MAPE additionally leaves out points where the truth is
0 (the ratio is undefined there) and is a fraction, as in the paper's table
(0.09 means 9 %). A metric over no valid point is 0.0, not NaN; use
:func:`valid_count` to tell "no error" from "no data".
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["valid_count", "mae", "rmse", "mape", "per_horizon"]


def _mask(pred: jnp.ndarray, mask: jnp.ndarray | None) -> jnp.ndarray:
    ok = jnp.ones(jnp.shape(pred), bool) if mask is None else jnp.broadcast_to(jnp.asarray(mask, bool), jnp.shape(pred))
    return ok


def _mean(values: jnp.ndarray, ok: jnp.ndarray, axis) -> jnp.ndarray:
    total = jnp.sum(jnp.where(ok, values, 0.0), axis=axis)
    count = jnp.sum(ok, axis=axis)
    return jnp.where(count > 0, total / jnp.maximum(count, 1), 0.0)


def valid_count(
    pred: jnp.ndarray, mask: jnp.ndarray | None = None, *, axis=None, truth: jnp.ndarray | None = None
) -> jnp.ndarray:
    """Number of points :func:`mae` and :func:`rmse` average over (int32), ``axis`` reduced.

    Without ``truth`` only ``mask`` is counted; with it, points whose truth is
    not finite are left out too, as the metrics leave them out. (:func:`mape`
    also leaves out ``truth == 0``: pass ``mask & (truth != 0)`` for its count.)
    """
    ok = _mask(pred, mask)
    if truth is not None:
        ok = ok & jnp.isfinite(truth)
    return jnp.sum(ok, axis=axis, dtype=jnp.int32)


def mae(pred: jnp.ndarray, truth: jnp.ndarray, mask: jnp.ndarray | None = None, *, axis=None) -> jnp.ndarray:
    """Mean absolute error.

    Args:
      pred, truth: same shape, float (units of the series, e.g. RV rate).
      mask: optional bool, broadcast to ``pred``; False points are left out.
      axis: static axes to average over (``None``: all).

    Returns:
      float32 array with ``axis`` reduced; 0 where no point is valid.
    """
    ok = _mask(pred, mask) & jnp.isfinite(truth)
    return _mean(jnp.abs(jnp.asarray(pred) - truth), ok, axis)


def rmse(pred: jnp.ndarray, truth: jnp.ndarray, mask: jnp.ndarray | None = None, *, axis=None) -> jnp.ndarray:
    """Root mean squared error (same arguments and conventions as :func:`mae`)."""
    ok = _mask(pred, mask) & jnp.isfinite(truth)
    return jnp.sqrt(_mean(jnp.square(jnp.asarray(pred) - truth), ok, axis))


def mape(pred: jnp.ndarray, truth: jnp.ndarray, mask: jnp.ndarray | None = None, *, axis=None) -> jnp.ndarray:
    """Mean absolute percentage error as a fraction; points with ``truth == 0`` are left out."""
    ok = _mask(pred, mask) & jnp.isfinite(truth) & (truth != 0)
    safe = jnp.where(ok, truth, 1.0)
    return _mean(jnp.abs((jnp.asarray(pred) - truth) / safe), ok, axis)


def per_horizon(metric, pred: jnp.ndarray, truth: jnp.ndarray, mask: jnp.ndarray | None = None, *, horizon_axis: int = -2):
    """A metric per forecast step: every axis but ``horizon_axis`` is averaged.

    Args:
      metric: :func:`mae`, :func:`rmse` or :func:`mape`.
      pred, truth: e.g. ``(B, H, n)`` rollouts and the matching truth.
      mask: optional bool broadcast to ``pred``.
      horizon_axis: static axis of the horizon (default ``-2`` for ``(..., H, n)``).

    Returns:
      ``(H,) float32``.
    """
    nd = jnp.ndim(pred)
    h = horizon_axis % nd
    return metric(pred, truth, mask, axis=tuple(a for a in range(nd) if a != h))
