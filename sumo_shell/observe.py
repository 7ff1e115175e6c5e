"""Per-step observations for the core: padding a Snapshot for the kernels, ground truth.

The crowdsensed view goes through ``mtjax.sensing``; the ground truth (what
SUMO knows and the coordinator never sees) is counted here with numpy.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from mtjax.sensing import Vehicles
from sumo_shell.state import Snapshot

__all__ = ["padded_vehicles", "GroundTruth", "ground_truth", "pad_size"]


def pad_size(n: int, multiple: int = 256) -> int:
    """Vehicle budget: ``n`` rounded up to a multiple (so kernels compile per size class)."""
    return max(multiple, -(-n // multiple) * multiple)


def padded_vehicles(snap: Snapshot, *, multiple: int = 256) -> Vehicles:
    """The snapshot as the sensing kernel's padded ``Vehicles``."""
    return Vehicles.pad(snap.x, snap.y, snap.segment, snap.is_rv, size=pad_size(len(snap.vid), multiple))


class GroundTruth(NamedTuple):
    """Simulator truth per segment (``(n_segments,)`` numpy arrays).

    Attributes:
      count: vehicles on the segment.
      rv_count: RVs on the segment.
      rv_rate: ``rv_count / count``, 0 where empty.
      mean_speed: m/s, 0 where empty.
      occupied: at least one vehicle.
    """

    count: np.ndarray
    rv_count: np.ndarray
    rv_rate: np.ndarray
    mean_speed: np.ndarray
    occupied: np.ndarray


def ground_truth(snap: Snapshot, n_segments: int) -> GroundTruth:
    """The simulator truth per segment of one snapshot (:class:`GroundTruth`, ``(n_segments,)`` arrays)."""
    on = snap.segment >= 0
    seg = snap.segment[on]
    count = np.bincount(seg, minlength=n_segments).astype(np.float32)
    rv = np.bincount(seg, weights=snap.is_rv[on].astype(np.float64), minlength=n_segments).astype(np.float32)
    speed = np.bincount(seg, weights=snap.speed[on].astype(np.float64), minlength=n_segments).astype(np.float32)
    occupied = count > 0
    safe = np.maximum(count, 1.0)
    return GroundTruth(count, rv, np.where(occupied, rv / safe, 0.0), np.where(occupied, speed / safe, 0.0), occupied)
