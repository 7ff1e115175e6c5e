"""CONST baseline: the last observed value, held for the whole horizon."""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Mapping

import numpy as np

from mtjax.forecast.base import check_history, load_model_file, save_model_file
from mtjax.forecast.dataset import ForecastSeries
from mtjax.graph import RoadGraph

__all__ = ["ConstConfig", "ConstForecaster", "FittedConst"]

NAME = "const"


@dataclasses.dataclass(frozen=True)
class ConstConfig:
    """CONST has no options besides the history it is handed (it uses the last step)."""

    history: int = 1


@dataclasses.dataclass(frozen=True)
class FittedConst:
    """The (parameter-free) fitted CONST model."""

    n_segments: int
    name: str = NAME

    @property
    def info(self) -> Mapping[str, Any]:
        return {}

    def predict(self, history: np.ndarray, horizon: int) -> np.ndarray:
        """``(B, K, E)`` -> ``(B, horizon, E)``: the last history step repeated."""
        h = check_history(history, n_segments=self.n_segments, min_steps=1, horizon=horizon)
        return np.repeat(h[:, -1:, :], horizon, axis=1)

    def save(self, path: str | os.PathLike) -> None:
        save_model_file(path, NAME, {"n_segments": self.n_segments}, {})


@dataclasses.dataclass(frozen=True)
class ConstForecaster:
    config: ConstConfig = ConstConfig()
    name: str = NAME

    @property
    def history(self) -> int:
        return self.config.history

    def fit(self, train: ForecastSeries, val: ForecastSeries) -> FittedConst:
        return FittedConst(n_segments=int(train.inputs.shape[-1]))

    def load(self, path: str | os.PathLike, graph: RoadGraph) -> FittedConst:
        cfg, _ = load_model_file(path, NAME)
        return FittedConst(n_segments=int(cfg["n_segments"]))
