"""Registry of forecasting models (name -> factory) and the propagation adapter.

``make_forecaster("var", ModelOptions(history=1))`` returns an unfitted
:class:`~mtjax.forecast.base.Forecaster`; :func:`load_fitted` reads any saved
model back, dispatching on the name stored in the file.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mtjax.forecast import const, dcrnn, var
from mtjax.forecast.base import (FittedForecaster, Forecaster, ModelFileError, check_history, load_model_file,
                                 save_model_file)
from mtjax.forecast.dataset import ForecastSeries
from mtjax.graph import RoadGraph

__all__ = [
    "ModelOptions",
    "ModelSpec",
    "UnknownModelError",
    "MODELS",
    "make_forecaster",
    "load_fitted",
    "quick_dcrnn_config",
    "PropagationForecaster",
    "FittedPropagation",
]


@dataclasses.dataclass(frozen=True)
class ModelOptions:
    """Options shared by every model factory.

    Attributes:
      history: input window ``K`` in steps (the paper: 1). CONST and
        propagation use the last step; VAR uses ``K`` lags; DCRNN encodes ``K`` steps.
      seed: seed for stochastic models (DCRNN).
      dcrnn: DCRNN options (``history`` and ``seed`` are overridden by the fields above).
      progress: where long fits report progress (one line per call).
    """

    history: int = 1
    seed: int = 0
    dcrnn: dcrnn.DcrnnConfig = dcrnn.DcrnnConfig()
    progress: Callable[[str], None] | None = None


def quick_dcrnn_config() -> dcrnn.DcrnnConfig:
    """A tiny DCRNN for smoke tests (seconds on a CPU; numbers meaningless)."""
    return dcrnn.DcrnnConfig(units=8, layers=1, decoder_steps=5, batch_size=8, epochs=2, batches_per_epoch=4,
                             patience=2, val_windows=16, predict_batch=16, ss_decay=10.0)


class UnknownModelError(ValueError):
    """A model name not in :data:`MODELS`."""


# --------------------------------------------------------------------------- propagation adapter


PROPAGATION = "propagation"


def _propagation_module():
    from mtjax.forecast import propagation  # the JAX-core model (owned elsewhere); imported lazily

    return propagation


@functools.lru_cache(maxsize=1)
def _jitted_rollouts() -> Callable:
    """Jitted ``(params, graph, x0 (B, E), horizon) -> (B, horizon, E)``.

    Uses ``propagation.rollout_many`` (batch on the trailing axis; measured ~3x
    faster than ``vmap`` over ``rollout`` on CPU) and transposes once outside the scan.
    """
    prop = _propagation_module()

    def many(params, graph, x0, horizon):
        return jnp.transpose(prop.rollout_many(params, graph, x0.T, horizon), (2, 0, 1))

    return jax.jit(many, static_argnums=(3,))


def _coefficient_count(params: Any) -> np.ndarray:
    """``(n,)`` fitted coefficients per segment besides the intercept (padding repeats the segment itself)."""
    nb = np.asarray(params.neighbours)
    count = (nb != np.arange(nb.shape[0])[:, None]).sum(1) + 1  # neighbours and the self term
    if hasattr(params, "lags"):
        count = count + np.asarray(params.lags).shape[0] + 1  # lags and the network mean
    return count


class _ValidationWindows(NamedTuple):
    """Validation rollouts every candidate is scored on: ``hist (W, context, E)``, ``truth`` / ``mask (W, h, E)``."""

    hist: np.ndarray
    truth: np.ndarray
    mask: np.ndarray


def _validation_windows(val: ForecastSeries, horizon: int, context: int, stride: int = 50) -> _ValidationWindows | None:
    """``horizon``-step windows from every ``stride``-th validation step, from step ``context - 1`` on
    (the longest history any candidate reads); ``None`` if the runs hold none."""
    r, t, e = val.inputs.shape
    h = max(1, min(int(horizon), t - context))
    starts = np.arange(context - 1, t - h, stride)
    if starts.size == 0:
        return None
    past = starts[:, None] + np.arange(-context + 1, 1)[None]  # (S, context)
    idx = starts[:, None] + np.arange(1, h + 1)[None]  # (S, h)
    return _ValidationWindows(val.inputs[:, past].reshape(-1, context, e), val.targets[:, idx].reshape(-1, h, e),
                              val.mask[:, idx].reshape(-1, h, e))


def _guard_windows(train: ForecastSeries, horizon: int, context: int, per_run: int) -> _ValidationWindows | None:
    """At most ``per_run`` evenly spaced ``horizon``-step windows of each training run (run-major order), from the
    same first step as :func:`_validation_windows`; ``None`` if the runs hold none."""
    t = train.inputs.shape[1]
    room = t - max(1, min(int(horizon), t - context)) - (context - 1)  # window starts _validation_windows can take
    return _validation_windows(train, horizon, context, stride=max(1, -(-room // max(1, int(per_run)))))


def _per_run_mae(abs_sum: np.ndarray, count: np.ndarray, runs: int) -> np.ndarray:
    """``(runs,)`` masked MAE per run from per-window sums in run-major order; inf where a run has no point."""
    a = np.asarray(abs_sum, np.float64).reshape(runs, -1).sum(1)
    c = np.asarray(count, np.float64).reshape(runs, -1).sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = a / c
    return np.where((c > 0) & np.isfinite(out), out, np.inf)


def _const_sums(windows: _ValidationWindows) -> tuple[np.ndarray, np.ndarray]:
    """Per-window ``(abs_sum, count)`` of CONST (the last history step held) on ``windows``."""
    err = np.where(windows.mask, np.abs(windows.hist[:, -1:, :] - windows.truth), 0.0)
    return err.sum((1, 2)), windows.mask.sum((1, 2))


def _dominated(name: str, in_sample: Mapping[str, np.ndarray], const: np.ndarray | None) -> bool:
    """Whether candidate ``name`` loses both to CONST and to ``filled`` on one of the training runs (``in_sample``:
    per candidate ``(runs,)`` rollout MAE on each; ``const``: CONST's on the same windows). Never ``filled``."""
    if name == "filled" or name not in in_sample or "filled" not in in_sample or const is None:
        return False
    ours, const = np.asarray(in_sample[name]), np.asarray(const)
    counted = np.isfinite(const) & (const > 0)  # a run where CONST is exact (or has no point) tells nothing
    return bool(np.any(counted & (ours > const) & (ours > np.asarray(in_sample["filled"]))))


def _ratios(in_sample: Mapping[str, np.ndarray], const: np.ndarray) -> dict[str, list[float | None]]:
    """Per candidate, MAE over CONST's per training run (6 digits); None where CONST's is 0 or has no point."""
    const = np.asarray(const, np.float64)
    ok = np.isfinite(const) & (const > 0)
    return {k: [round(float(a / c), 6) if good and np.isfinite(a) else None
                for a, c, good in zip(np.asarray(v, np.float64), const, ok)] for k, v in in_sample.items()}


def _select_candidate(val_mae: Mapping[str, float], in_sample: Mapping[str, np.ndarray], const: np.ndarray | None,
                      margin: float) -> str:
    """The candidate kept: ``filled`` (the paper's fit) unless another is lower on validation MAE by more than
    ``margin`` (a fraction), among those not :func:`_dominated` on a training run (empty ``in_sample``: validation
    alone decides).

    With one or two validation runs a 0.3 % edge was measured to flip to a fit 2x worse on the test runs; a fit
    that on one of its own training runs loses both to holding the value and to the paper's fit was measured to
    lose on such a run (a night) in the test set too.
    """
    eligible = [k for k in val_mae if not _dominated(k, in_sample, const)]
    best = min(eligible, key=lambda k: val_mae[k])
    if "filled" in val_mae and val_mae[best] > (1.0 - margin) * val_mae["filled"]:
        best = "filled"
    return best


def _validation_mae(fitted: "FittedPropagation", windows: _ValidationWindows | None) -> float:
    """Masked MAE of the candidate's rollouts over ``windows`` (through its own ``predict``); inf if none."""
    if windows is None or not windows.mask.any():
        return float("inf")
    pred = fitted.predict(windows.hist, windows.truth.shape[1])
    mae = float(np.abs(pred - windows.truth)[windows.mask].mean())
    return mae if np.isfinite(mae) else float("inf")  # a rollout that blows up is never the one kept


class _CandidateSpec(NamedTuple):
    """Static options of :func:`_jitted_candidate` (hashable: one compilation per spec and shape)."""

    width: int  # predecessor-table width
    buckets: tuple[int, ...]  # propagation.degree_buckets of the graph
    observed_robust: bool  # `observed` with a Huber loss
    iterations: int  # reweighting passes of the Huber fits
    context_groups: tuple  # context._checked's static neighbour groups (() without context)
    lags: tuple[int, ...]  # context lags
    scored: bool  # validation windows given: each candidate scored in its own fitting call

    def for_candidate(self, name: str) -> "_CandidateSpec":
        """This spec with the options ``name`` does not read reset, so that one candidate's
        compiled call is shared by every set of candidates it is fitted among."""
        uses_context = name in ("context", "context_huber")
        return self._replace(
            width=0 if uses_context else self.width,
            buckets=() if uses_context else self.buckets,
            observed_robust=self.observed_robust and name == "observed",
            iterations=self.iterations if name in ("observed", "context_huber") else 0,
            context_groups=self.context_groups if uses_context else (),
            lags=self.lags if uses_context else (),
        )


@functools.lru_cache(maxsize=16)
def _jitted_candidate(spec: _CandidateSpec, name: str) -> Callable:
    """One jitted call that fits candidate ``name`` and scores it on the validation windows.

    ``(graph, x (R, T, E), seen (R, T, E), huber (), nb, nbm, context_huber (), hist (W, C, E),
    truth (W, h, E), mask (W, h, E)) -> (params, (abs_sum (W,), count (W,)) or None)``. The
    Huber thresholds are arguments, so the compiled call serves every dataset of a shape. One call
    per candidate, dispatched before any result is read: while XLA runs one, Python traces and
    lowers the next (one call for all of them measured slower in a fresh process on the
    20-run set, which lost that overlap). The per-window sums are pooled on the host, in float64
    (:func:`_pooled_mae`).
    """
    prop = _propagation_module()
    from mtjax.forecast import context as ctx

    def fit_one(graph, x, seen, huber, nb, nbm, c_huber):
        if name == "filled":
            return prop.fit(graph, x, width=spec.width, observed_inputs=False, chunk=512, buckets=spec.buckets)
        if name == "observed":
            return prop.fit(graph, x, seen, width=spec.width, observed_inputs=False, chunk=512, buckets=spec.buckets,
                            huber=huber if spec.observed_robust else None, iterations=spec.iterations)
        robust = name == "context_huber"
        return ctx._fit_compiled(x, None, nb, nbm, c_huber, groups=spec.context_groups, lags=spec.lags,
                                 use_mean=True, ridge=1e-5, chunk=256, robust=robust, iterations=spec.iterations)

    def window_sums(params, graph, hist, truth, mask):
        h = truth.shape[1]
        if hasattr(params, "lags"):
            need = ctx.context_steps(spec.lags)
            out = ctx.rollout_many(params, jnp.transpose(hist[:, -need:], (1, 2, 0)), h)
        else:
            out = prop.rollout_many(params, graph, hist[:, -1].T, h)
        err = jnp.where(mask, jnp.abs(jnp.transpose(out, (2, 0, 1)) - truth), 0.0)
        return err.sum((1, 2)), mask.sum((1, 2))

    def run(graph, x, seen, huber, nb, nbm, c_huber, hist, truth, mask):
        params = fit_one(graph, x, seen, huber, nb, nbm, c_huber)
        return params, (window_sums(params, graph, hist, truth, mask) if spec.scored else None)

    return jax.jit(run)


def _pooled_mae(sums: tuple[np.ndarray, np.ndarray]) -> float:
    """Masked MAE pooled over windows from per-window ``(abs_sum, count)``; inf if none or not finite (a rollout
    that blows up is never the one kept)."""
    return float(_per_run_mae(sums[0], sums[1], 1)[0])


@functools.lru_cache(maxsize=1)
def _jitted_context_rollouts() -> Callable:
    """Jitted ``(params, history (B, H, E), horizon) -> (B, horizon, E)`` for the context variant."""
    from mtjax.forecast import context

    def many(params, hist, horizon):
        return jnp.transpose(context.rollout_many(params, jnp.transpose(hist, (1, 2, 0)), horizon), (2, 0, 1))

    return jax.jit(many, static_argnums=(2,))


@dataclasses.dataclass(frozen=True, eq=False)
class FittedPropagation:
    """Adapter around fitted ``mtjax.forecast.propagation`` parameters.

    Attributes:
      params: ``propagation.PropagationParams`` (``F = 1`` feature), or
        ``context.ContextParams`` (the junction-neighbourhood variant with self
        lags and the network mean, ``fit_info["fit_on"] == "context"``).
      graph: the segment graph they were fitted on.
    """

    params: Any
    graph: RoadGraph
    fit_info: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    name: str = PROPAGATION

    @property
    def info(self) -> Mapping[str, Any]:
        return self.fit_info

    @property
    def context_steps(self) -> int:
        """History steps the rollout reads (1, or ``max(lags) + 1`` for the context variant)."""
        lags = getattr(self.params, "lags", None)
        return 1 if lags is None else int(np.max(np.asarray(lags), initial=0)) + 1

    def predict(self, history: np.ndarray, horizon: int) -> np.ndarray:
        """``(B, K, E)`` -> ``(B, horizon, E)``: rolled out from the last history step(s).

        The context variant reads the last :attr:`context_steps` steps; a
        shorter history is padded at the front with its oldest step.
        """
        h = check_history(history, n_segments=self.graph.n_segments, min_steps=1, horizon=horizon)
        if not hasattr(self.params, "lags"):
            out = _jitted_rollouts()(self.params, self.graph, jnp.asarray(h[:, -1, :]), int(horizon))
            return np.asarray(out, dtype=np.float32)
        need = self.context_steps
        if h.shape[1] < need:
            h = np.concatenate([np.repeat(h[:, :1], need - h.shape[1], axis=1), h], axis=1)
        out = _jitted_context_rollouts()(self.params, jnp.asarray(h[:, -need:]), int(horizon))
        return np.asarray(out, dtype=np.float32)

    def save(self, path: str | os.PathLike) -> None:
        arrays = {k: np.asarray(v) for k, v in self.params._asdict().items()}  # fields by name
        save_model_file(path, PROPAGATION, {"info": dict(self.fit_info)}, arrays)


@dataclasses.dataclass(frozen=True)
class PropagationForecaster:
    """Fits the propagation model three (or four) ways and keeps the best on validation.

    Candidates (``info["fit_on"]``):

    * ``filled``: the paper's least squares on the filled series (every
      transition), predecessors and a self term (``propagation.fit``);
    * ``observed``: the same model on only the transitions whose target was
      observed (the points the benchmark scores), Huber loss with threshold
      ``huber_scale`` x the spread of the observed targets, fitted by
      ``iterations`` reweighting passes: the crowdsensed estimate jumps (one RV
      entering a segment of few vehicles), and least squares chases those
      jumps at the expense of the typical point that MAE scores;
    * ``context``: ``mtjax.forecast.context`` on the filled series: the
      junction neighbourhood (predecessors, successors, segments sharing a
      successor), self lags ``context_lags`` and the network mean. It reads
      ``max(context_lags) + 1`` steps of history (:attr:`context_steps`);
    * ``context_huber`` (only with ``context_huber_scale``): the same model
      refitted with a Huber loss (that scale x the spread, ``iterations``
      passes).

    With ``select_on_val`` every candidate is scored by its validation MAE
    over ``val_horizon``-step rollouts from the same starts, and ``filled``
    is kept unless another is lower by more than ``select_margin``: which is
    better depends on the target (RV rate or vehicle count) and was measured,
    not assumed. With ``in_sample_guard`` a candidate that on one of the
    training runs it was fitted on loses both to CONST (the last value held)
    and to ``filled`` is left out first (``guard_windows`` rollout windows per
    run, scored in the same call; ``info["in_sample_vs_const"]``: each
    candidate's MAE over CONST's per training run, None where CONST is exact
    or the run has no point there, and such a run never counts): the validation runs are
    one or two times of day, and such a fit fails on that time of day in the
    test runs too (measured: ``observed`` on the embedded city's vehicle count,
    1.5x CONST's MAE on the night training run and on the night test run,
    while it won the evening validation run).

    Attributes:
      history: input window of the paper's model (only the last step is used).
      huber_scale: Huber threshold relative to the target's spread.
      iterations: reweighting passes.
      select_on_val: choose among the candidates on the validation runs
        (False: ``observed`` only).
      val_horizon: rollout length of that validation score.
      select_margin: another candidate replaces ``filled`` only if its
        validation MAE is lower by more than this fraction.
      context_lags: self lags of the ``context`` candidates; ``()`` leaves
        them out.
      in_sample_guard: leave out candidates that lose to CONST and ``filled`` on a training run.
      guard_windows: rollout windows per training run the guard scores (at least 1).
      context_huber_scale: Huber threshold of the ``context_huber``
        candidate, relative to the target's spread; ``None`` (default) leaves
        it out. Measured: at 0.25 it won the 100-step MAE of a small test set
        but lost on every validation set, so it was never the one kept, and
        its passes cost more than the other candidates together.
    """

    history: int = 1
    huber_scale: float | None = 0.5
    iterations: int = 3
    select_on_val: bool = True
    val_horizon: int = 100
    select_margin: float = 0.01
    context_lags: tuple[int, ...] = (20, 60)
    context_huber_scale: float | None = None
    in_sample_guard: bool = True
    guard_windows: int = 4
    name: str = PROPAGATION

    @property
    def context_steps(self) -> int:
        """History steps the fitted model may read: ``max(context_lags) + 1`` with the context candidate."""
        if not (self.select_on_val and self.context_lags):
            return max(1, int(self.history))
        from mtjax.forecast.context import context_steps

        return max(int(self.history), context_steps(tuple(self.context_lags)))

    def limited_to(self, steps: int, *, train_steps: int | None = None,
                   val_steps: int | None = None) -> "PropagationForecaster":
        """This forecaster, without the context candidates if they would read more than ``steps`` of
        history, or if runs of ``train_steps`` / ``val_steps`` are too short to fit / score them."""
        return self if self._context_fits(steps, train_steps, val_steps) else dataclasses.replace(self, context_lags=())

    def _context_fits(self, steps: int | None, train_steps: int | None, val_steps: int | None) -> bool:
        """The context candidates can run: history room, one transition past the lags to fit, and
        validation runs long enough to score ``val_horizon`` steps from the same starts as the others."""
        if not (self.select_on_val and self.context_lags):
            return True  # nothing to leave out
        need = self.context_steps
        return ((steps is None or need <= steps) and (train_steps is None or train_steps >= need + 1)
                and (val_steps is None or val_steps >= need + int(self.val_horizon)))

    def fit(self, train: ForecastSeries, val: ForecastSeries) -> FittedPropagation:
        from mtjax.graph import junction_neighbourhood, max_degree

        if self.in_sample_guard and int(self.guard_windows) < 1:
            raise ValueError(f"guard_windows must be at least 1, got {self.guard_windows} "
                             "(in_sample_guard=False turns the guard off)")
        seen = train.mask
        spread = float(np.std(train.targets[seen])) if seen.any() else 1.0
        huber = None if self.huber_scale is None else float(self.huber_scale * max(spread, 1e-6))
        width = max(1, int(max_degree(train.graph)))
        buckets = _propagation_module().degree_buckets(train.graph, width)
        x = jnp.asarray(train.inputs, dtype=jnp.float32)

        c_huber = None if self.context_huber_scale is None else float(self.context_huber_scale * max(spread, 1e-6))
        with_context = (self.select_on_val and bool(self.context_lags)
                        and self._context_fits(None, train.inputs.shape[1], val.inputs.shape[1]))
        names: tuple[str, ...] = ("filled", "observed") if self.select_on_val else ("observed",)
        e = train.graph.n_segments
        nb, nbm = jnp.zeros((e, 1), jnp.int32), jnp.zeros((e, 1), bool)  # unread without context
        groups: tuple = ()
        lags: tuple[int, ...] = ()
        if with_context:
            from mtjax.forecast import context as ctx

            _, _, nb, nbm, groups, lags = ctx._checked(x, *junction_neighbourhood(train.graph), None,
                                                        tuple(self.context_lags))
            names += ("context",) + (("context_huber",) if c_huber is not None else ())
        windows = guard = None
        if len(names) > 1:  # the same windows for every candidate, built once
            context = self.context_steps if with_context else max(int(self.history), 1)
            windows = _validation_windows(val, self.val_horizon, context)
            if self.in_sample_guard and windows is not None:
                guard = _guard_windows(train, self.val_horizon, context, self.guard_windows)
                if guard is not None and guard.truth.shape[1] != windows.truth.shape[1]:
                    guard = None  # runs of other lengths: another horizon, not scored in the same call
        scored = windows
        if guard is not None:  # scored in the same call, after the validation windows
            scored = _ValidationWindows(*(np.concatenate([a, b]) for a, b in zip(windows, guard)))
        hist, truth, mask = scored if scored is not None else (np.zeros((0, 1, e), np.float32),) * 2 + (
            np.zeros((0, 1, e), bool),)
        spec = _CandidateSpec(width, buckets, huber is not None, int(self.iterations), groups, lags,
                              windows is not None)
        args = (train.graph, x, jnp.asarray(seen), 0.0 if huber is None else huber, nb, nbm,
                0.0 if c_huber is None else c_huber, hist, truth, mask)
        # Dispatched before the first result is read, the heaviest first: XLA runs them while Python
        # traces the next.
        order = sorted(names, key=("observed", "context_huber", "context", "filled").index)
        results = {name: _jitted_candidate(spec.for_candidate(name), name)(*args) for name in order}
        params_by = {name: results[name][0] for name in names}
        sums = {name: tuple(np.asarray(a) for a in results[name][1]) for name in names if results[name][1] is not None}
        fitted = {name: FittedPropagation(p, train.graph) for name, p in params_by.items()}
        n_val = 0 if windows is None else windows.hist.shape[0]
        in_sample: dict[str, np.ndarray] = {}
        const = None
        if len(names) > 1:
            scores = {name: (_pooled_mae(tuple(a[:n_val] for a in sums[name])) if name in sums else float("inf"))
                      for name in names}
            if guard is not None:  # each candidate's rollout MAE on each training run, and CONST's
                runs = train.inputs.shape[0]
                const = _per_run_mae(*_const_sums(guard), runs)
                in_sample = {name: _per_run_mae(*(a[n_val:] for a in sums[name]), runs) for name in sums}
        else:
            scores = {name: 0.0 for name in names}
        best = _select_candidate(scores, in_sample, const, self.select_margin)
        params = fitted[best].params
        n_obs = np.asarray(params.n_obs)
        info = {
            "history_used": fitted[best].context_steps, "self_loop": True, "fit_on": best,
            "huber": huber if best == "observed" else (c_huber if best == "context_huber" else None),
            "iterations": int(self.iterations) if ((best == "observed" and huber is not None)
                                                   or (best == "context_huber" and c_huber is not None)) else 0,
            "val_mae": {k: float(v) for k, v in scores.items()},
            **({"in_sample_vs_const": _ratios(in_sample, const),
                "left_out_in_sample": sorted(k for k in in_sample if _dominated(k, in_sample, const))}
               if in_sample else {}),
            "segments_without_data": int(np.sum(n_obs == 0)),
            # fewer transitions than coefficients: these hold their value (CONST), see propagation.fit
            "segments_held_constant": int(np.sum(n_obs < 1 + _coefficient_count(params)))}
        if best.startswith("context"):
            info.update(lags=[int(v) for v in np.asarray(params.lags)], neighbourhood="junction", network_mean=True)
        return FittedPropagation(params, train.graph, info)

    def load(self, path: str | os.PathLike, graph: RoadGraph) -> FittedPropagation:
        from mtjax.forecast import context

        prop = _propagation_module()
        meta, arrays = load_model_file(path, PROPAGATION)
        kind = context.ContextParams if "lag_weight" in arrays else prop.PropagationParams
        missing = [k for k in kind._fields if k not in arrays]
        if missing:
            raise ModelFileError(f"{path}: propagation model lacks {missing}")
        params = kind(**{k: jnp.asarray(arrays[k]) for k in kind._fields})
        if params.intercept.shape[0] != graph.n_segments:
            raise ModelFileError(f"{path}: parameters for {params.intercept.shape[0]} segments, "
                                 f"graph has {graph.n_segments}")
        return FittedPropagation(params, graph, dict(meta.get("info", {})))


# --------------------------------------------------------------------------- registry


class ModelSpec(NamedTuple):
    """A registry entry: ``factory(options) -> Forecaster``."""

    name: str
    description: str
    factory: Callable[[ModelOptions], Forecaster]


def _dcrnn(o: ModelOptions) -> Forecaster:
    cfg = dataclasses.replace(o.dcrnn, history=o.history, seed=o.seed)
    return dcrnn.DcrnnForecaster(cfg, progress=o.progress)


MODELS: Mapping[str, ModelSpec] = {
    s.name: s
    for s in (
        ModelSpec("const", "CONST: last observed value held constant", lambda o: const.ConstForecaster(
            const.ConstConfig(history=o.history))),
        ModelSpec("var", "VAR(p=history), statsmodels; constant segments dropped, ridge fallback",
                  lambda o: var.VarForecaster(var.VarConfig(history=o.history))),
        ModelSpec("dcrnn", "DCRNN (Li et al. 2018): DCGRU encoder-decoder, flax/optax", _dcrnn),
        ModelSpec(PROPAGATION, "graph propagation (this paper), mtjax.forecast.propagation; candidates chosen on "
                               "validation, one over the junction neighbourhood + lags + network mean (context)",
                  lambda o: PropagationForecaster(history=o.history)),
    )
}


def make_forecaster(name: str, options: ModelOptions = ModelOptions()) -> Forecaster:
    """The unfitted model ``name`` (see :data:`MODELS`)."""
    spec = MODELS.get(name)
    if spec is None:
        raise UnknownModelError(f"unknown model {name!r}; available: {', '.join(MODELS)}")
    return spec.factory(options)


def load_fitted(path: str | os.PathLike, graph: RoadGraph) -> FittedForecaster:
    """Loads any model saved with ``FittedForecaster.save``."""
    p = Path(path)
    if not p.is_file():
        raise ModelFileError(f"model file not found: {p}")
    try:
        with np.load(p, allow_pickle=False) as z:
            name = json.loads(str(z["__header__"]))["model"]
    except Exception as e:
        raise ModelFileError(f"cannot read model file {p}: {type(e).__name__}: {e}") from None
    return make_forecaster(name).load(p, graph)
