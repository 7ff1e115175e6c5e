"""Who leads each approach of the RV-controllable junctions: the RV share of queue-head vehicle-seconds.

RV control can only hold an RV, so what matters for it is an RV *at the head*
of an approach, not the RV share of a road on average. An observer (it never
acts, it reads no more than the snapshot): per step and per approach segment of
each listed junction (a segment whose end is that junction), the head is the
vehicle on it closest to the junction's centre, counted while it is within
``head_m`` of the centre. ``stats()`` gives head-seconds and RV head-seconds per
junction (``head_s_by_junction``, ``rv_head_s_by_junction``) and ``rv_head_share`` over all of them.
"""

from __future__ import annotations

import numpy as np

from sumo_shell.actions import NO_ACTIONS, Actions
from sumo_shell.network import RoadNetwork
from sumo_shell.state import Snapshot, StateView

__all__ = ["QueueHeads"]


class QueueHeads:
    """A ``sumo_shell.loop.Controller`` that only measures queue heads at ``junction_ids``."""

    name = "queue_heads"

    def __init__(self, network: RoadNetwork, junction_ids, *, head_m: float = 50.0) -> None:
        self.ids = tuple(j for j in junction_ids if j in network.junctions)
        index = {j: k for k, j in enumerate(self.ids)}
        self.seg_junction = np.array([index.get(j, -1) for j in network.to_junction], np.int32)  # (E,) or -1
        self.centre = np.array([[network.junctions[j].x, network.junctions[j].y] for j in self.ids], np.float64).reshape(-1, 2)
        self.head_m = float(head_m)
        self.head_s = np.zeros(len(self.ids), np.float64)
        self.rv_head_s = np.zeros(len(self.ids), np.float64)

    def on_step(self, snap: Snapshot, state: StateView) -> Actions:
        self._measure(snap, state.step_length_s)
        return NO_ACTIONS

    def _measure(self, snap: Snapshot, dt: float) -> None:
        if not self.ids or snap.vid.size == 0:
            return
        seg = snap.segment
        j = np.where(seg >= 0, self.seg_junction[np.maximum(seg, 0)], -1)
        rows = np.flatnonzero(j >= 0)
        if rows.size == 0:
            return
        jj = j[rows]
        d = np.hypot(snap.x[rows] - self.centre[jj, 0], snap.y[rows] - self.centre[jj, 1])
        near = d <= self.head_m
        rows, jj, d = rows[near], jj[near], d[near]
        if rows.size == 0:
            return
        order = np.lexsort((d, seg[rows]))  # per approach segment, nearest first
        rows, jj = rows[order], jj[order]
        first = np.ones(rows.size, bool)
        first[1:] = seg[rows][1:] != seg[rows][:-1]
        heads, hj = rows[first], jj[first]
        np.add.at(self.head_s, hj, dt)
        np.add.at(self.rv_head_s, hj[snap.is_rv[heads]], dt)

    def stats(self) -> dict:
        total = float(self.head_s.sum())
        return {
            "rv_head_share": round(float(self.rv_head_s.sum()) / total, 4) if total else None,
            "head_s": round(total, 1),
            "rv_head_share_by_junction": {
                j: (round(float(r / h), 4) if h else None) for j, r, h in zip(self.ids, self.rv_head_s, self.head_s)
            },
            "head_s_by_junction": {j: round(float(h), 1) for j, h in zip(self.ids, self.head_s)},
            "rv_head_s_by_junction": {j: round(float(r), 1) for j, r in zip(self.ids, self.rv_head_s)},
        }
