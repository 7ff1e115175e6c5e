"""What a controller asks of the simulation in one step, as typed numpy arrays.

Controllers compute ``Actions`` from arrays and return them from ``on_step``;
``sumo_shell.session.SumoSession.apply`` is the only code that acts through
libsumo. Vehicles are named by their stable index (``Snapshot.vid``). Within
one ``Actions``, routes are applied first, then speed modes, then speed
commands, each in list order (a later entry for the same vehicle wins).
"""

from __future__ import annotations

from typing import Iterator, NamedTuple, Sequence

import numpy as np

__all__ = ["Actions", "ActionList", "NO_ACTIONS", "ApplyResult", "RELEASE", "SPEED_MODE_DEFAULT", "SPEED_MODE_RIGHT_OF_WAY", "check_actions"]

RELEASE = -1.0  # a speed command of -1 m/s hands the vehicle back to SUMO's own driving
SPEED_MODE_DEFAULT = 31  # SUMO's default speed mode: every check on
SPEED_MODE_RIGHT_OF_WAY = 7  # safe speed, accel and decel bounds kept; approaching foes and signals ignored


class Actions(NamedTuple):
    """One step's commands (``R`` reroutes with ``S`` segments in all, ``K`` speed commands, ``M`` speed modes).

    Attributes:
      route_vid: ``(R,) int32`` vehicles given a new route.
      route_offsets: ``(R + 1,) int64``; route ``r`` is ``route_segments[route_offsets[r]:route_offsets[r + 1]]``.
      route_segments: ``(S,) int32`` segment indices, each route starting at the vehicle's current segment.
      speed_vid: ``(K,) int32``; speed: ``(K,) float64`` m/s for the next step (``RELEASE``: SUMO drives again).
      mode_vid: ``(M,) int32``; mode: ``(M,) int32`` SUMO speed-mode bits.
    """

    route_vid: np.ndarray
    route_offsets: np.ndarray
    route_segments: np.ndarray
    speed_vid: np.ndarray
    speed: np.ndarray
    mode_vid: np.ndarray
    mode: np.ndarray

    @property
    def empty(self) -> bool:
        return not (self.route_vid.size or self.speed_vid.size or self.mode_vid.size)

    def routes(self) -> Iterator[tuple[int, np.ndarray]]:
        """``(vid, segments)`` per reroute, in order."""
        for r, vid in enumerate(self.route_vid.tolist()):
            yield vid, self.route_segments[self.route_offsets[r] : self.route_offsets[r + 1]]


def _i32(a=()) -> np.ndarray:
    return np.asarray(a, np.int32).reshape(-1)


NO_ACTIONS = Actions(_i32(), np.zeros(1, np.int64), _i32(), _i32(), np.zeros(0, np.float64), _i32(), _i32())


class ApplyResult(NamedTuple):
    """What ``SumoSession.apply`` did: reroutes SUMO accepted / skipped (vehicle gone or route refused)."""

    routes_applied: int = 0
    routes_failed: int = 0


class ActionList:
    """Collects one controller's commands in order, then ``build()`` gives the ``Actions``."""

    def __init__(self) -> None:
        self._route_vid: list[int] = []
        self._routes: list[Sequence[int]] = []
        self._speed_vid: list[int] = []
        self._speed: list[float] = []
        self._mode_vid: list[int] = []
        self._mode: list[int] = []

    def route(self, vid: int, segments: Sequence[int]) -> None:
        self._route_vid.append(int(vid))
        self._routes.append(segments)

    def speed(self, vids: Sequence[int], speeds: Sequence[float] | float) -> None:
        vids = [int(v) for v in vids]
        self._speed_vid += vids
        self._speed += [float(speeds)] * len(vids) if np.isscalar(speeds) else [float(s) for s in speeds]

    def mode(self, vids: Sequence[int], mode: int) -> None:
        vids = [int(v) for v in vids]
        self._mode_vid += vids
        self._mode += [int(mode)] * len(vids)

    def build(self) -> Actions:
        if not (self._route_vid or self._speed_vid or self._mode_vid):
            return NO_ACTIONS
        lengths = [len(r) for r in self._routes]
        offsets = np.zeros(len(lengths) + 1, np.int64)
        np.cumsum(lengths, out=offsets[1:])
        segments = np.concatenate([_i32(r) for r in self._routes]) if self._routes else _i32()
        return Actions(
            _i32(self._route_vid), offsets, segments, _i32(self._speed_vid), np.asarray(self._speed, np.float64),
            _i32(self._mode_vid), _i32(self._mode),
        )  # fmt: skip


def check_actions(actions: Actions, n_segments: int, n_vehicles: int) -> None:
    """Raises ``ValueError`` naming the first malformed field (shapes, dtypes, ranges, NaN speeds)."""
    a = actions
    for name in Actions._fields:
        arr = getattr(a, name)
        if not isinstance(arr, np.ndarray) or arr.ndim != 1:
            raise ValueError(f"Actions.{name} must be a 1-d numpy array, got {type(arr).__name__}")
    pairs = (("route_vid", "route_offsets", 1), ("speed_vid", "speed", 0), ("mode_vid", "mode", 0))
    for vid_name, other, extra in pairs:
        if getattr(a, other).size != getattr(a, vid_name).size + extra:
            raise ValueError(f"Actions.{other} has {getattr(a, other).size} entries for {getattr(a, vid_name).size} in {vid_name}")
    for name in ("route_vid", "speed_vid", "mode_vid"):
        v = getattr(a, name)
        if v.size and (v.min() < 0 or v.max() >= n_vehicles):
            raise ValueError(f"Actions.{name}: vehicle index {int(v.max() if v.max() >= n_vehicles else v.min())} is not a known vehicle")
    off = a.route_offsets
    if off[0] != 0 or off[-1] != a.route_segments.size or (np.diff(off) < 1).any():
        raise ValueError("Actions.route_offsets must start at 0, grow by at least 1 and end at len(route_segments)")
    if a.route_segments.size and (a.route_segments.min() < 0 or a.route_segments.max() >= n_segments):
        raise ValueError(f"Actions.route_segments: segment index outside [0, {n_segments})")
    if not np.isfinite(a.speed).all() or ((a.speed < 0) & (a.speed != RELEASE)).any():
        raise ValueError("Actions.speed must be finite and >= 0 m/s (or RELEASE, -1)")
    if a.mode.size and (a.mode.min() < 0 or a.mode.max() > 0xFFFF):
        raise ValueError("Actions.mode: speed-mode bits outside [0, 65535]")
