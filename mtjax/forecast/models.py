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

    Built on the stable ``propagation.rollout`` (vmapped over start states) rather than
    ``rollout_many``, whose batch layout is an internal performance choice.
    """
    prop = _propagation_module()
    many = jax.vmap(prop.rollout, in_axes=(None, None, 0, None))
    return jax.jit(many, static_argnums=(3,))


@dataclasses.dataclass(frozen=True, eq=False)
class FittedPropagation:
    """Adapter around fitted ``mtjax.forecast.propagation`` parameters.

    Attributes:
      params: ``propagation.PropagationParams`` (``F = 1`` feature).
      graph: the segment graph they were fitted on.
    """

    params: Any
    graph: RoadGraph
    fit_info: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    name: str = PROPAGATION

    @property
    def info(self) -> Mapping[str, Any]:
        return self.fit_info

    def predict(self, history: np.ndarray, horizon: int) -> np.ndarray:
        """``(B, K, E)`` -> ``(B, horizon, E)``: ``propagation.rollout`` from the last history step."""
        h = check_history(history, n_segments=self.graph.n_segments, min_steps=1, horizon=horizon)
        out = _jitted_rollouts()(self.params, self.graph, jnp.asarray(h[:, -1, :]), int(horizon))
        return np.asarray(out, dtype=np.float32)

    def save(self, path: str | os.PathLike) -> None:
        arrays = {k: np.asarray(v) for k, v in self.params._asdict().items()}  # fields by name
        save_model_file(path, PROPAGATION, {"info": dict(self.fit_info)}, arrays)


@dataclasses.dataclass(frozen=True)
class PropagationForecaster:
    """Fits ``propagation.fit(graph, series)`` (least squares, self term on).

    It is fitted on the filled training inputs (the series it is fed when
    forecasting), without a mask; forecasts start from the last history step.
    """

    history: int = 1
    name: str = PROPAGATION

    def fit(self, train: ForecastSeries, val: ForecastSeries) -> FittedPropagation:
        prop = _propagation_module()
        params = prop.fit(train.graph, jnp.asarray(train.inputs, dtype=jnp.float32))
        n_obs = np.asarray(params.n_obs)
        return FittedPropagation(params, train.graph, {"history_used": 1, "self_loop": True,
                                                       "segments_without_data": int(np.sum(n_obs == 0))})

    def load(self, path: str | os.PathLike, graph: RoadGraph) -> FittedPropagation:
        prop = _propagation_module()
        meta, arrays = load_model_file(path, PROPAGATION)
        missing = [k for k in prop.PropagationParams._fields if k not in arrays]
        if missing:
            raise ModelFileError(f"{path}: propagation model lacks {missing}")
        params = prop.PropagationParams(**{k: jnp.asarray(arrays[k]) for k in prop.PropagationParams._fields})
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
        ModelSpec(PROPAGATION, "graph propagation (this paper), mtjax.forecast.propagation",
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
