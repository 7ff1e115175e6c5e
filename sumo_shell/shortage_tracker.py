"""RV shortage index over a run, under every definition the experiments report.

Per (step, segment) the index is ``max(0, P_target - P)``, 0 where
``P > P_target`` (the paper's formula). Definitions (all over segments or
pairs that held vehicles):

- ``pair_mean``: mean over (step, segment) pairs that hold vehicles;
- ``segment_time_mean`` (the primary one until [3/6]): per segment the mean over the steps it
  holds vehicles, then the mean over segments that ever held vehicles;
- ``cumulative``: per segment RV-steps / vehicle-steps over the run, then the index;
- ``crowdsensed``: the segment time-mean of the coordinator's own ``P_e``
  estimates (steps where an RV reported on the segment);
- ``vehicle_weighted`` (primary): the mean over vehicle-steps of the index of the
  segment each vehicle is on (an empty road weighs nothing, so re-routed RVs
  touring empty roads cannot lower it: no denominator effect).

With :meth:`ShortageTracker.update_view` fed each step (the coordinator's ``view``), the summary
also says how much of the true deficit that view shows (``visibility``:
``mtjax.shortage.deficit_visibility`` summed over the run).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mtjax.shortage import DeficitVisibility, deficit_visibility, visibility_shares
from sumo_shell.observe import GroundTruth

__all__ = ["ShortageTracker", "DEFINITIONS", "PRIMARY"]

DEFINITIONS = ("pair_mean", "segment_time_mean", "cumulative", "crowdsensed", "vehicle_weighted")
PRIMARY = "vehicle_weighted"
# one step's visibility sums added to a running (fields,) total kept on the device: no host sync per step
# (float32: a run's counts exactly, its deficit sums to about 1e-6 relative)
_ADD_VISIBILITY = jax.jit(lambda total, *step: total + jnp.stack(deficit_visibility(*step)))


class ShortageTracker:
    """Accumulates shortage indices; ``summary()`` gives every definition."""

    def __init__(self, n_segments: int, target: float) -> None:
        self.target = float(target)
        z = lambda dt=np.float64: np.zeros(n_segments, dt)  # noqa: E731
        self._si_sum, self._occ_steps = z(), z()
        self._rv_steps, self._veh_steps = z(), z()
        self._est_sum, self._est_steps = z(), z()
        self._pair_sum = 0.0
        self._pairs = 0
        self._vw_sum = 0.0  # sum over vehicle-steps of the index of the vehicle's segment
        self._vw_n = 0.0
        self._view: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # the last view, until the step's truth
        self._vis = jnp.zeros(len(DeficitVisibility._fields), jnp.float32)
        self._vis_steps = 0

    def update_truth(self, truth: GroundTruth) -> None:
        occ = truth.occupied
        si = np.where(occ, np.maximum(0.0, self.target - truth.rv_rate), 0.0)
        self._si_sum += si
        self._occ_steps += occ
        self._pair_sum += float(si.sum())
        self._pairs += int(occ.sum())
        self._rv_steps += truth.rv_count
        self._veh_steps += truth.count
        self._vw_sum += float((si * truth.count).sum())
        self._vw_n += float(truth.count.sum())
        if self._view is not None:  # the view of this step against this step's truth
            p_e, n_e, observed = self._view
            self._vis = _ADD_VISIBILITY(self._vis, truth.count, truth.rv_rate, occ, n_e, p_e, observed,
                                        np.float32(self.target))  # fmt: skip
            self._vis_steps += 1
            self._view = None

    def update_view(self, p_e: np.ndarray, n_e: np.ndarray, observed: np.ndarray) -> None:
        """What the coordinator detects on this step (``Coordinator.view``), scored at the next :meth:`update_truth`."""
        self._view = (np.asarray(p_e, np.float32), np.asarray(n_e, np.float32), np.asarray(observed, bool))

    def visibility(self) -> dict | None:
        """Shares of the run's true deficit the view showed (None without views; a share is None with nothing to divide)."""
        if not self._vis_steps:
            return None
        v = dict(zip(DeficitVisibility._fields, np.asarray(self._vis, np.float64).tolist()))
        shares = {k: None if x is None else round(x, 5) for k, x in visibility_shares(v).items()}
        return {"steps": self._vis_steps, "deficit_rv_steps": round(v["deficit"], 3), **shares}

    def update_estimate(self, p_e: np.ndarray, observed: np.ndarray) -> None:
        self._est_sum += np.where(observed, np.maximum(0.0, self.target - p_e), 0.0)
        self._est_steps += observed

    def per_segment(self) -> np.ndarray:
        """``(n,) float64`` segment time-mean index; NaN where the segment never held a vehicle."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self._occ_steps > 0, self._si_sum / self._occ_steps, np.nan)

    def cumulative_rates(self) -> np.ndarray:
        """``(n,) float64`` per segment RV-steps / vehicle-steps over the run (the ``cumulative`` basis); NaN where never held."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self._veh_steps > 0, self._rv_steps / self._veh_steps, np.nan)

    def summary(self) -> dict:
        seg = self.per_segment()
        held = self._veh_steps > 0
        cum_rate = np.where(held, self._rv_steps / np.maximum(self._veh_steps, 1), 0.0)
        cum = np.maximum(0.0, self.target - cum_rate)[held]
        seen = self._est_steps > 0
        est = (self._est_sum[seen] / self._est_steps[seen]) if seen.any() else np.zeros(0)
        hist, _ = np.histogram(seg[np.isfinite(seg)], bins=np.linspace(0.0, 1.0, 11))
        return {
            "pair_mean": self._pair_sum / self._pairs if self._pairs else 0.0,
            "vehicle_weighted": self._vw_sum / self._vw_n if self._vw_n else 0.0,
            "segment_time_mean": float(np.nanmean(seg)) if np.isfinite(seg).any() else 0.0,
            "cumulative": float(cum.mean()) if cum.size else 0.0,
            "crowdsensed": float(est.mean()) if est.size else 0.0,
            "segments_with_vehicles": int(np.isfinite(seg).sum()),
            "histogram_0.1": hist.tolist(),
            **({"visibility": vis} if (vis := self.visibility()) is not None else {}),
        }
