"""The forecasting dataset: on-disk format, validation, run splits and target series.

A dataset is a directory holding ``dataset.npz`` (compressed arrays) and
``meta.json``. With ``R`` runs (seeds), ``T`` steps and ``E`` segments:

=================  ===========  ==================================================
array              shape/dtype  meaning
=================  ===========  ==================================================
``est_rv_rate``    (R,T,E) f32  crowdsensed RV penetration estimate P_e (0 where
                                ``est_mask`` is False), fraction in [0, 1]
``est_count``      (R,T,E) f32  crowdsensed vehicle count N_e = |RV_e| / P_e
``est_mask``       (R,T,E) bool at least one RV on the segment (estimate exists)
``true_rv_rate``   (R,T,E) f32  simulator RV share on the segment (0 if empty)
``true_count``     (R,T,E) f32  simulator vehicle count on the segment
``true_mask``      (R,T,E) bool segment held at least one vehicle
``mean_speed``     (R,T,E) f32  mean vehicle speed, m/s (0 if empty)
``senders``        (A,) i32     arc tails: traffic may go ``senders[k] -> receivers[k]``
``receivers``      (A,) i32     arc heads
``length``         (E,) f32     segment length, metres
=================  ===========  ==================================================

``meta.json``: ``{"format": 1, "network": path, "network_sha256": hex,
"scenario": name, "seeds": [...], "steps": T, "features": {name: unit},
"created_by": command}``.

This module is host-side numpy (shapes depend on data, nothing here is jitted).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np

from mtjax.files import atomic_write, file_sha256, write_text_atomic
from mtjax.graph import RoadGraph

__all__ = [
    "DatasetError",
    "ForecastDataset",
    "ForecastSeries",
    "Split",
    "FORMAT_VERSION",
    "FEATURE_UNITS",
    "save_dataset",
    "load_dataset",
    "file_sha256",
    "split_by_run",
    "fill_forward",
    "target_series",
    "tiny_synthetic_dataset",
]

FORMAT_VERSION = 1
DATA_FILE = "dataset.npz"
META_FILE = "meta.json"

#: Per-step arrays ``(R, T, E)`` and their dtypes.
STEP_ARRAYS: dict[str, type] = {
    "est_rv_rate": np.float32,
    "est_count": np.float32,
    "est_mask": np.bool_,
    "true_rv_rate": np.float32,
    "true_count": np.float32,
    "true_mask": np.bool_,
    "mean_speed": np.float32,
}
#: Default units written to ``meta.json["features"]``.
FEATURE_UNITS: dict[str, str] = {
    "est_rv_rate": "fraction",
    "est_count": "vehicles",
    "est_mask": "bool",
    "true_rv_rate": "fraction",
    "true_count": "vehicles",
    "true_mask": "bool",
    "mean_speed": "m/s",
}

Target = Literal["rv_rate", "count"]
Truth = Literal["est", "true"]


class DatasetError(ValueError):
    """A dataset is missing, malformed or not the one expected (one-line message)."""


@dataclasses.dataclass(frozen=True, eq=False)
class ForecastDataset:
    """Per-segment traffic time series of ``R`` runs on one network.

    Construction casts dtypes and validates shapes and finiteness, raising
    :class:`DatasetError`. Array fields are described in the module docstring.
    """

    est_rv_rate: np.ndarray
    est_count: np.ndarray
    est_mask: np.ndarray
    true_rv_rate: np.ndarray
    true_count: np.ndarray
    true_mask: np.ndarray
    mean_speed: np.ndarray
    senders: np.ndarray
    receivers: np.ndarray
    length: np.ndarray
    network: str = ""
    network_sha256: str = ""
    scenario: str = ""
    seeds: tuple[int, ...] = ()
    features: dict[str, str] = dataclasses.field(default_factory=lambda: dict(FEATURE_UNITS))
    created_by: str = ""

    def __post_init__(self) -> None:
        for name, dtype in STEP_ARRAYS.items():
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=dtype))
        object.__setattr__(self, "senders", _as_int32("senders", self.senders))
        object.__setattr__(self, "receivers", _as_int32("receivers", self.receivers))
        object.__setattr__(self, "length", np.asarray(self.length, dtype=np.float32))
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        _validate(self)

    @property
    def n_runs(self) -> int:
        return int(self.est_rv_rate.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.est_rv_rate.shape[1])

    @property
    def n_segments(self) -> int:
        return int(self.est_rv_rate.shape[2])

    def graph(self) -> RoadGraph:
        """The segment graph (speed and lanes at their defaults)."""
        return RoadGraph.from_arrays(self.senders, self.receivers, self.length)

    def select_runs(self, runs: np.ndarray | list[int]) -> "ForecastDataset":
        """A dataset with only the runs ``runs`` (indices into the run axis)."""
        idx = np.asarray(runs, dtype=np.int64)
        seeds = tuple(self.seeds[i] for i in idx) if len(self.seeds) == self.n_runs else self.seeds
        return dataclasses.replace(self, seeds=seeds, **{n: getattr(self, n)[idx] for n in STEP_ARRAYS})

    def slice_steps(self, start: int, stop: int) -> "ForecastDataset":
        """A dataset with steps ``start:stop`` of every run."""
        return dataclasses.replace(self, **{n: getattr(self, n)[:, start:stop] for n in STEP_ARRAYS})


def _as_int32(name: str, a: np.ndarray) -> np.ndarray:
    arr = np.asarray(a)
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise DatasetError(f"{name} must be integer, got {arr.dtype}")
    return arr.astype(np.int32).reshape(-1)


_RATE_SLACK = 1e-5  # float32 rounding of a count ratio
#: Physical ranges of the value arrays (masked cells hold 0, inside every range).
_RANGES = (
    ("est_rv_rate", 0.0, 1.0 + _RATE_SLACK),
    ("true_rv_rate", 0.0, 1.0 + _RATE_SLACK),
    ("est_count", 0.0, np.inf),
    ("true_count", 0.0, np.inf),
    ("mean_speed", 0.0, np.inf),
)


def _validate(ds: ForecastDataset) -> None:
    shape = ds.est_rv_rate.shape
    if len(shape) != 3:
        raise DatasetError(f"est_rv_rate must be (runs, steps, segments), got shape {shape}")
    for name in STEP_ARRAYS:
        arr = getattr(ds, name)
        if arr.shape != shape:
            raise DatasetError(f"inconsistent shapes: {name} is {arr.shape}, est_rv_rate is {shape}")
        if arr.dtype != np.bool_ and not np.all(np.isfinite(arr)):
            bad = int(np.sum(~np.isfinite(arr)))
            raise DatasetError(f"{name} holds {bad} NaN/inf values")
    if 0 in shape:
        raise DatasetError(f"dataset is empty: {shape[0]} runs x {shape[1]} steps x {shape[2]} segments")
    for name, lo, hi in _RANGES:
        arr = getattr(ds, name)
        if arr.min() < lo or arr.max() > hi:
            bad = int(np.sum((arr < lo) | (arr > hi)))
            raise DatasetError(f"{name} holds {bad} values outside [{lo:g}, {hi:g}] (min {arr.min():g}, max {arr.max():g})")
    n_seg = shape[2]
    if ds.length.shape != (n_seg,):
        raise DatasetError(f"inconsistent shapes: length is {ds.length.shape}, expected ({n_seg},)")
    if not np.all(np.isfinite(ds.length)):
        raise DatasetError("length holds NaN/inf values")
    if ds.length.size and ds.length.min() < 0:
        raise DatasetError(f"length holds {int(np.sum(ds.length < 0))} negative values")
    if ds.senders.shape != ds.receivers.shape:
        raise DatasetError(f"inconsistent shapes: senders {ds.senders.shape} vs receivers {ds.receivers.shape}")
    if ds.senders.size and (min(ds.senders.min(), ds.receivers.min()) < 0
                            or max(ds.senders.max(), ds.receivers.max()) >= n_seg):
        raise DatasetError(f"arc endpoint outside segments 0..{n_seg - 1}")
    if ds.seeds and len(ds.seeds) != shape[0]:
        raise DatasetError(f"inconsistent shapes: {len(ds.seeds)} seeds for {shape[0]} runs")


def save_dataset(ds: ForecastDataset, directory: str | os.PathLike) -> Path:
    """Writes ``ds`` into ``directory``: its two files, each atomically, and nothing else.

    ``dataset.npz`` goes first and ``meta.json`` (which records the data file's
    SHA-256) last, so a reader either sees the complete new dataset or a
    mismatch it reports. Other files in ``directory`` are never touched.

    Returns:
      The dataset directory.
    """
    target = Path(directory)
    target.mkdir(parents=True, exist_ok=True)
    arrays = {n: getattr(ds, n) for n in (*STEP_ARRAYS, "senders", "receivers", "length")}
    atomic_write(target / DATA_FILE, lambda tmp: np.savez_compressed(tmp, **arrays), suffix=".npz")
    meta = {
        "format": FORMAT_VERSION,
        "network": ds.network,
        "network_sha256": ds.network_sha256,
        "scenario": ds.scenario,
        "seeds": list(ds.seeds),
        "steps": ds.n_steps,
        "features": dict(ds.features),
        "created_by": ds.created_by,
        "data_sha256": file_sha256(target / DATA_FILE),
    }
    write_text_atomic(target / META_FILE, json.dumps(meta, indent=1) + "\n")
    return target


def load_dataset(directory: str | os.PathLike, *, expect_sha256: str | None = None) -> ForecastDataset:
    """Reads and validates a dataset directory.

    Args:
      directory: folder with ``dataset.npz`` and ``meta.json``.
      expect_sha256: if given, the network hash the dataset must carry.

    Raises:
      DatasetError: missing directory or files, unreadable files, unknown
        format, NaN/inf values, inconsistent shapes, or a network hash
        differing from ``expect_sha256``.
    """
    d = Path(directory)
    if not d.is_dir():
        raise DatasetError(f"dataset directory not found: {d}")
    for name in (DATA_FILE, META_FILE):
        if not (d / name).is_file():
            raise DatasetError(f"dataset {d} lacks {name}")
    try:
        meta = json.loads((d / META_FILE).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"cannot read {d / META_FILE}: {e}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_VERSION:
        got = meta.get("format") if isinstance(meta, dict) else None
        raise DatasetError(f"{d / META_FILE}: unsupported format {got!r}, expected {FORMAT_VERSION}")
    sha = str(meta.get("network_sha256", ""))
    if expect_sha256 is not None and sha.lower() != expect_sha256.strip().lower():
        raise DatasetError(
            f"network hash mismatch: dataset was built on {sha[:12] or '<none>'}..., expected {expect_sha256[:12]}..."
        )
    try:
        with np.load(d / DATA_FILE, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile/pickle/OS errors all mean the same to a user
        raise DatasetError(f"cannot read {d / DATA_FILE}: {type(e).__name__}: {e}") from None
    needed = (*STEP_ARRAYS, "senders", "receivers", "length")
    missing = [k for k in needed if k not in arrays]
    if missing:
        raise DatasetError(f"{d / DATA_FILE} lacks arrays: {', '.join(missing)}")
    seeds, features, steps = meta.get("seeds", []), meta.get("features", FEATURE_UNITS), meta.get("steps")
    if not isinstance(seeds, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in seeds):
        raise DatasetError(f"{d / META_FILE}: seeds must be a list of integers, got {seeds!r:.60}")
    if not isinstance(features, dict):
        raise DatasetError(f"{d / META_FILE}: features must be an object of name: unit, got {features!r:.60}")
    if "steps" in meta and (not isinstance(steps, int) or isinstance(steps, bool)):
        raise DatasetError(f"{d / META_FILE}: steps must be an integer, got {steps!r:.60}")
    for k in needed:
        if arrays[k].dtype.kind not in "biuf":
            raise DatasetError(f"{d / DATA_FILE}: {k} must be numeric, got dtype {arrays[k].dtype}")
    ds = ForecastDataset(
        **{k: arrays[k] for k in needed},
        network=str(meta.get("network", "")),
        network_sha256=sha,
        scenario=str(meta.get("scenario", "")),
        seeds=tuple(seeds),
        features=dict(features),
        created_by=str(meta.get("created_by", "")),
    )
    if "steps" in meta and steps != ds.n_steps:
        raise DatasetError(f"inconsistent shapes: meta.json says {meta['steps']} steps, arrays have {ds.n_steps}")
    if meta.get("data_sha256") and file_sha256(d / DATA_FILE) != meta["data_sha256"]:
        raise DatasetError(f"{d / DATA_FILE} does not match {META_FILE} (a write was interrupted?); collect it again")
    return ds


class Split(NamedTuple):
    """Train / validation / test parts of a dataset.

    Attributes:
      train, val, test: the parts.
      mode: ``"by_run"`` (whole runs) or ``"by_time"`` (contiguous time blocks
        of every run, used when there are fewer than 3 runs).
      description: one human-readable line saying what went where.
    """

    train: ForecastDataset
    val: ForecastDataset
    test: ForecastDataset
    mode: str
    description: str


def split_by_run(ds: ForecastDataset, train: float = 0.7, test: float = 0.2, val: float = 0.1) -> Split:
    """Splits as in the paper: 70 % train, 20 % test, 10 % validation, by run.

    Order is deterministic and never shuffled: the first runs train, the next
    validate, the last test. Counts: ``n_test = max(1, round(test * R))``,
    ``n_val = max(1, round(val * R))``, the rest train (20 runs: 14/2/4).
    With fewer than 3 runs every run is cut along time into contiguous blocks
    ``[0, train*T)`` train, then validation, then the last ``test*T`` steps
    test; time is never shuffled inside a run.

    Raises:
      DatasetError: fractions not positive or not summing to 1, or too few
        runs/steps to give every part at least one.
    """
    fr = (train, val, test)
    if min(fr) <= 0 or abs(sum(fr) - 1.0) > 1e-6:
        raise DatasetError(f"split fractions train={train}, val={val}, test={test} must be > 0 and sum to 1")
    r = ds.n_runs
    if r >= 3:
        n_test = max(1, round(test * r))
        n_val = max(1, round(val * r))
        n_train = r - n_test - n_val
        if n_train < 1:
            raise DatasetError(f"{r} runs are too few for a train/val/test split by run")
        idx = np.arange(r)
        desc = (f"by run: runs 0-{n_train - 1} train, {n_train}-{n_train + n_val - 1} validation, "
                f"{n_train + n_val}-{r - 1} test")
        return Split(ds.select_runs(idx[:n_train]), ds.select_runs(idx[n_train:n_train + n_val]),
                     ds.select_runs(idx[n_train + n_val:]), "by_run", desc)
    t = ds.n_steps
    a = int(round(train * t))
    b = int(round((train + val) * t))
    if a < 2 or b - a < 2 or t - b < 2:
        raise DatasetError(f"{t} steps are too few to split {r} run(s) along time")
    desc = (f"by time (only {r} run(s)): steps 0-{a - 1} train, {a}-{b - 1} validation, "
            f"{b}-{t - 1} test, in every run")
    return Split(ds.slice_steps(0, a), ds.slice_steps(a, b), ds.slice_steps(b, t), "by_time", desc)


class ForecastSeries(NamedTuple):
    """The one target series the forecasters see, for a set of runs.

    Attributes:
      inputs: ``(R, T, E) float32`` model input: the target carried forward
        from its last observed value where masked, 0 before the first
        observation in a run.
      targets: ``(R, T, E) float32`` raw target values (meaningless where masked).
      mask: ``(R, T, E) bool`` where the target exists (metrics and masked
        losses only use these points).
      graph: the segment graph.
    """

    inputs: np.ndarray
    targets: np.ndarray
    mask: np.ndarray
    graph: RoadGraph


def fill_forward(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Carries the last observed value forward along time (axis -2).

    Args:
      values: ``(..., T, E)`` series.
      mask: ``(..., T, E) bool`` observed points.

    Returns:
      ``(..., T, E) float32``: ``values`` where observed, else the last observed
      value of that segment earlier in the same run, else 0.
    """
    t = values.shape[-2]
    steps = np.arange(t).reshape((t, 1))
    last = np.where(mask, steps, -1)
    last = np.maximum.accumulate(last, axis=-2)
    filled = np.take_along_axis(values, np.maximum(last, 0), axis=-2)
    return np.where(last >= 0, filled, 0.0).astype(np.float32)


def target_series(ds: ForecastDataset, *, target: Target = "rv_rate", truth: Truth = "est") -> ForecastSeries:
    """Selects the forecast target.

    Args:
      ds: the dataset (or one split part).
      target: ``"rv_rate"`` (RV penetration, the paper's target) or ``"count"``
        (vehicles on the segment).
      truth: ``"est"`` (crowdsensed ``est_*``, masked by ``est_mask``: what the
        coordinator sees) or ``"true"`` (simulator ``true_*``; the RV rate is
        masked by ``true_mask``, the true count is defined everywhere, 0 on an
        empty segment).

    Returns:
      The series used both to train the models and to score them.
    """
    if target not in ("rv_rate", "count") or truth not in ("est", "true"):
        raise DatasetError(f"unknown target/truth {target!r}/{truth!r}")
    values = getattr(ds, f"{truth}_{target}")
    if truth == "true" and target == "count":
        mask = np.ones(values.shape, dtype=bool)
    else:
        mask = getattr(ds, f"{truth}_mask")
    return ForecastSeries(fill_forward(values, mask), values, mask, ds.graph())


def tiny_synthetic_dataset(
    *, runs: int = 4, steps: int = 60, seed: int = 0, rows: int = 2, cols: int = 3
) -> ForecastDataset:
    """SYNTHETIC data for unit tests of model plumbing only; never a benchmark.

    A ``rows x cols`` grid of two-way segments (``E = 2 * (rows*(cols-1) +
    cols*(rows-1))``) where each segment's RV share and count follow a noisy
    linear propagation from its predecessors, with random masking. The
    numbers mean nothing about traffic.
    """
    rng = np.random.default_rng(seed)
    segs: list[tuple[int, int]] = []
    for r in range(rows):
        for c in range(cols):
            n = r * cols + c
            if c + 1 < cols:
                segs += [(n, n + 1), (n + 1, n)]
            if r + 1 < rows:
                segs += [(n, n + cols), (n + cols, n)]
    index = {s: i for i, s in enumerate(segs)}
    arcs = [(index[a], index[b]) for a in segs for b in segs if a[1] == b[0] and b[1] != a[0]]
    senders = np.array([a for a, _ in arcs], dtype=np.int32)
    receivers = np.array([b for _, b in arcs], dtype=np.int32)
    e = len(segs)
    w = np.zeros((e, e))
    w[receivers, senders] = 1.0
    w /= np.maximum(w.sum(axis=1, keepdims=True), 1.0)
    base = rng.uniform(0.2, 0.6, size=e)
    rate = np.empty((runs, steps, e))
    count = np.empty((runs, steps, e))
    rate[:, 0] = rng.uniform(0.1, 0.9, size=(runs, e))
    count[:, 0] = rng.uniform(1, 10, size=(runs, e))
    for t in range(1, steps):
        rate[:, t] = np.clip(0.5 * rate[:, t - 1] + 0.3 * rate[:, t - 1] @ w.T + 0.2 * base
                             + rng.normal(0, 0.03, size=(runs, e)), 0.0, 1.0)
        count[:, t] = np.maximum(0.6 * count[:, t - 1] + 0.3 * count[:, t - 1] @ w.T + 0.5
                                 + rng.normal(0, 0.3, size=(runs, e)), 0.0)
    true_mask = count > 0.5
    est_mask = true_mask & (rng.uniform(size=count.shape) < 0.8)
    est_rate = np.where(est_mask, np.clip(rate + rng.normal(0, 0.02, size=rate.shape), 0.01, 1.0), 0.0)
    est_count = np.where(est_mask, count * rng.uniform(0.9, 1.1, size=count.shape), 0.0)
    return ForecastDataset(
        est_rv_rate=est_rate, est_count=est_count, est_mask=est_mask,
        true_rv_rate=np.where(true_mask, rate, 0.0), true_count=count, true_mask=true_mask,
        mean_speed=np.where(true_mask, 10.0, 0.0),
        senders=senders, receivers=receivers, length=np.full(e, 100.0),
        network="<synthetic grid>", network_sha256="0" * 64, scenario="tiny_synthetic",
        seeds=tuple(range(runs)), created_by="mtjax.forecast.dataset.tiny_synthetic_dataset",
    )
