"""VAR baseline: vector auto-regression fitted with statsmodels.

``y_t = c + sum_{i=1..p} A_i y_{t-i}`` over the segments that vary, fitted by
least squares with :class:`statsmodels.tsa.api.VAR` (``trend="c"``), then
rolled forward in numpy (the same recursion as ``VARResults.forecast``, but
for a batch of windows at once).

Failure handling (reported in ``FittedVar.info``):

* Constant segments (including all-zero ones: a segment no RV ever reached)
  make statsmodels refuse ``trend="c"``; they are dropped from the VAR and
  forecast by carrying their last history value forward (which equals the
  constant while it stays constant).
* Too few training rows for the ``1 + p*E`` regressors, or a design whose
  Gram matrix is numerically rank deficient (collinear segments, condition
  number above ``max_condition``), would give an interpolating or exploding
  least-squares fit: the coefficients are then solved as a ridge regression
  with penalty ``ridge * mean(diag(Z'Z))`` on the lag terms (not the intercept).
  If statsmodels raises or returns non-finite coefficients, the ridge is used too.
* statsmodels sees the training runs concatenated, so ``R-1`` transition pairs
  straddle a run boundary (13 of ~28,000 rows for 14 runs of 2,000 steps);
  the ridge path builds its lags per run and has none.
* Only the coefficients are read from the results: ``summary()`` and standard
  errors are never computed (at hundreds of series they are enormous).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Mapping

import numpy as np

from mtjax.forecast.base import check_history, load_model_file, save_model_file
from mtjax.forecast.dataset import ForecastSeries
from mtjax.graph import RoadGraph

__all__ = ["VarConfig", "VarForecaster", "FittedVar", "lagged_design"]

NAME = "var"


@dataclasses.dataclass(frozen=True)
class VarConfig:
    """VAR options.

    Attributes:
      history: lag order ``p`` (the paper: 1).
      ridge: relative ridge penalty of the fallback solver.
      const_tol: a segment whose training std is at most this is constant.
      max_condition: Gram condition number above which the ridge is used.
      max_stability_check: skip the companion-matrix eigenvalues above this size.
    """

    history: int = 1
    ridge: float = 1e-3
    const_tol: float = 1e-8
    max_condition: float = 1e10
    max_stability_check: int = 2500


def lagged_design(series: np.ndarray, p: int) -> tuple[np.ndarray, np.ndarray]:
    """Lag design per run (no pair crosses a run boundary).

    Args:
      series: ``(R, T, k)`` float64.
      p: lag order.

    Returns:
      ``(Z, Y)``: ``(R*(T-p), 1 + p*k)`` rows ``[1, y_{t-1}, ..., y_{t-p}]``
      and ``(R*(T-p), k)`` targets ``y_t``.
    """
    r, t, k = series.shape
    lags = [series[:, p - i:t - i] for i in range(1, p + 1)]
    z = np.concatenate([np.ones((r, t - p, 1)), *lags], axis=-1).reshape(r * (t - p), 1 + p * k)
    return z, series[:, p:].reshape(r * (t - p), k)


@dataclasses.dataclass(frozen=True, eq=False)
class FittedVar:
    """A fitted VAR.

    Attributes:
      n_segments: ``E``.
      kept: ``(k,) int64`` indices of the segments in the VAR.
      intercept: ``(k,) float64``.
      coefs: ``(p, k, k) float64``; ``coefs[i] @ y_{t-i-1}``.
      fit_info: solver, dropped segments, stability.
    """

    n_segments: int
    kept: np.ndarray
    intercept: np.ndarray
    coefs: np.ndarray
    fit_info: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    name: str = NAME

    @property
    def lags(self) -> int:
        return int(self.coefs.shape[0])

    @property
    def info(self) -> Mapping[str, Any]:
        return self.fit_info

    def predict(self, history: np.ndarray, horizon: int) -> np.ndarray:
        """``(B, K, E)`` -> ``(B, horizon, E)``, ``K >= p``."""
        p = self.lags
        h = check_history(history, n_segments=self.n_segments, min_steps=p, horizon=horizon)
        out = np.repeat(h[:, -1:, :], horizon, axis=1)  # dropped segments: last value
        if self.kept.size == 0:
            return out
        window = [h[:, -i, self.kept].astype(np.float64) for i in range(1, p + 1)]  # y_t, y_{t-1}, ...
        for step in range(horizon):
            y = self.intercept + sum(window[i] @ self.coefs[i].T for i in range(p))
            out[:, step, self.kept] = y
            window = [y, *window[:-1]]
        return out

    def save(self, path: str | os.PathLike) -> None:
        save_model_file(path, NAME, {"n_segments": self.n_segments, "info": dict(self.fit_info)},
                        {"kept": self.kept, "intercept": self.intercept, "coefs": self.coefs})


def _spectral_radius(coefs: np.ndarray, limit: int) -> float | None:
    p, k, _ = coefs.shape
    if p * k > limit or k == 0:
        return None
    comp = np.zeros((p * k, p * k))
    comp[:k] = np.concatenate(list(coefs), axis=1)
    comp[k:, :-k] = np.eye((p - 1) * k)
    return float(np.max(np.abs(np.linalg.eigvals(comp))))


@dataclasses.dataclass(frozen=True)
class VarForecaster:
    config: VarConfig = VarConfig()
    name: str = NAME

    @property
    def history(self) -> int:
        return self.config.history

    def fit(self, train: ForecastSeries, val: ForecastSeries) -> FittedVar:
        cfg = self.config
        p = cfg.history
        x = np.asarray(train.inputs, dtype=np.float64)
        r, t, e = x.shape
        if t <= p + 1:
            raise ValueError(f"VAR({p}) needs more than {p + 1} training steps per run, got {t}")
        std = x.reshape(r * t, e).std(axis=0)
        kept = np.flatnonzero(std > cfg.const_tol)
        info: dict[str, Any] = {"lags": p, "segments": e, "dropped_constant": int(e - kept.size)}
        k = kept.size
        if k == 0:
            info["solver"] = "none (all segments constant)"
            return FittedVar(e, kept, np.zeros(0), np.zeros((p, 0, 0)), info)
        xs = x[:, :, kept]
        z, y = lagged_design(xs, p)
        gram = z.T @ z
        eig = np.linalg.eigvalsh(gram)
        cond = float(eig[-1] / max(eig[0], 1e-300))
        info["condition"] = cond
        reason = None
        if z.shape[0] <= z.shape[1]:
            reason = f"{z.shape[0]} rows for {z.shape[1]} regressors"
        elif not np.isfinite(cond) or cond > cfg.max_condition:
            reason = f"rank deficient design (condition {cond:.2g})"
        intercept = coefs = None
        if reason is None:
            try:
                intercept, coefs = _fit_statsmodels(xs, p)
                info["solver"] = "statsmodels"
            except (ValueError, np.linalg.LinAlgError) as err:
                reason = f"statsmodels failed: {type(err).__name__}: {err}"
            else:
                if not (np.all(np.isfinite(intercept)) and np.all(np.isfinite(coefs))):
                    reason = "statsmodels returned non-finite coefficients"
        if reason is not None:
            intercept, coefs = _fit_ridge(z, y, gram, p, cfg.ridge)
            info["solver"] = "ridge"
            info["ridge_reason"] = reason
        rho = _spectral_radius(coefs, cfg.max_stability_check)
        info["spectral_radius"] = rho
        info["stable"] = None if rho is None else bool(rho < 1.0)
        return FittedVar(e, kept.astype(np.int64), intercept, coefs, info)

    def load(self, path: str | os.PathLike, graph: RoadGraph) -> FittedVar:
        cfg, a = load_model_file(path, NAME)
        return FittedVar(int(cfg["n_segments"]), a["kept"].astype(np.int64), a["intercept"], a["coefs"],
                         dict(cfg.get("info", {})))


def _fit_statsmodels(xs: np.ndarray, p: int) -> tuple[np.ndarray, np.ndarray]:
    from statsmodels.tsa.api import VAR  # heavy import, only when fitting

    r, t, k = xs.shape
    res = VAR(xs.reshape(r * t, k)).fit(maxlags=p, trend="c")
    return np.asarray(res.intercept, dtype=np.float64), np.asarray(res.coefs, dtype=np.float64)


def _fit_ridge(z: np.ndarray, y: np.ndarray, gram: np.ndarray, p: int, ridge: float) -> tuple[np.ndarray, np.ndarray]:
    n_reg = gram.shape[0]
    k = y.shape[1]
    scale = float(np.mean(np.diag(gram)[1:])) if n_reg > 1 else 1.0
    pen = np.full(n_reg, ridge * max(scale, 1e-12))
    pen[0] = 0.0
    beta = np.linalg.solve(gram + np.diag(pen), z.T @ y)  # (1 + p*k, k)
    intercept = beta[0]
    coefs = beta[1:].reshape(p, k, k).transpose(0, 2, 1)  # coefs[i][row=target, col=regressor]
    return intercept, coefs
