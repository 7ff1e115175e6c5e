"""The forecaster interface shared by every benchmark model, and model files.

A :class:`Forecaster` is an unfitted model with its options; ``fit(train,
val)`` returns a new immutable :class:`FittedForecaster` (nothing is stored on
the forecaster itself), whose ``predict(history, horizon)`` rolls the model
forward. A fitted model saves to one ``.npz`` file and loads back through its
forecaster's ``load``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np

from mtjax.files import atomic_write
from mtjax.forecast.dataset import ForecastSeries
from mtjax.graph import RoadGraph

__all__ = [
    "Forecaster",
    "FittedForecaster",
    "ModelFileError",
    "check_history",
    "save_model_file",
    "load_model_file",
]


@runtime_checkable
class FittedForecaster(Protocol):
    """A fitted model.

    Attributes:
      name: registry name of the model (``"const"``, ``"var"``, ...).
      info: JSON-able facts about the fit (dropped segments, epochs, ...).
    """

    name: str

    @property
    def info(self) -> Mapping[str, Any]: ...

    def predict(self, history: np.ndarray, horizon: int) -> np.ndarray:
        """Forecasts ``horizon`` steps after each history window.

        Args:
          history: ``(B, K, E) float32`` the last ``K`` (filled) observations
            of ``B`` windows, oldest first; ``K`` at least the model's history.
          horizon: number of steps to forecast, >= 1.

        Returns:
          ``(B, horizon, E) float32`` forecasts for steps ``t+1 .. t+horizon``.
        """
        ...

    def save(self, path: str | os.PathLike) -> None:
        """Writes the fitted model to one ``.npz`` file."""
        ...


@runtime_checkable
class Forecaster(Protocol):
    """An unfitted model with its options."""

    name: str
    history: int

    def fit(self, train: ForecastSeries, val: ForecastSeries) -> FittedForecaster:
        """Fits on the training runs; ``val`` is for early stopping / checks."""
        ...

    def load(self, path: str | os.PathLike, graph: RoadGraph) -> FittedForecaster:
        """Reads a model written by ``FittedForecaster.save``."""
        ...


class ModelFileError(ValueError):
    """A model file is missing, of another model, or malformed."""


def check_history(history: np.ndarray, *, n_segments: int, min_steps: int, horizon: int) -> np.ndarray:
    """Validates a ``(B, K, E)`` history batch and returns it as float32."""
    h = np.asarray(history, dtype=np.float32)
    if h.ndim != 3 or h.shape[2] != n_segments:
        raise ValueError(f"history must be (windows, steps, {n_segments}), got {h.shape}")
    if h.shape[1] < min_steps:
        raise ValueError(f"history has {h.shape[1]} steps, the model needs {min_steps}")
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    return h


def save_model_file(path: str | os.PathLike, name: str, config: Mapping[str, Any],
                    arrays: Mapping[str, np.ndarray]) -> None:
    """Writes ``arrays`` plus a JSON ``config`` and the model ``name`` to an npz file."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    header = json.dumps({"model": name, "config": dict(config)})
    payload = {f"a/{k}": np.asarray(v) for k, v in arrays.items()}
    atomic_write(p, lambda tmp: np.savez_compressed(tmp, __header__=np.array(header), **payload), suffix=".npz")


def load_model_file(path: str | os.PathLike, name: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Reads a file written by :func:`save_model_file`, checking the model name.

    Returns:
      ``(config, arrays)``.
    """
    p = Path(path)
    if not p.is_file():
        raise ModelFileError(f"model file not found: {p}")
    try:
        with np.load(p, allow_pickle=False) as z:
            header = json.loads(str(z["__header__"]))
            arrays = {k[2:]: z[k] for k in z.files if k.startswith("a/")}
    except Exception as e:
        raise ModelFileError(f"cannot read model file {p}: {type(e).__name__}: {e}") from None
    if header.get("model") != name:
        raise ModelFileError(f"{p} holds a {header.get('model')!r} model, not {name!r}")
    return dict(header.get("config", {})), arrays
