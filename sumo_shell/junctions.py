"""SUMO ``.net.xml`` -> the layout of each junction that Stop/Go control can run at.

For every candidate junction (signalized by default, the ones the paper
controls; priority-type junctions on request) this module gives:

* its approaches: incoming passenger road segments, put into 4 slots by the
  bearing they come from (counter-clockwise, 90 degrees apart), so a 3-way
  junction leaves one slot empty;
* the 8 movement directions ``2 * slot + turn`` with ``turn`` 0 = straight,
  1 = left (SUMO ``dir`` ``s`` / ``l``, ``L``); right turns (``r``, ``R``) are
  free and U-turns (``t``) are absent, so neither is a movement;
* incoming lane -> movements, (from edge, to edge) -> movement, and the
  internal lanes of each movement, following split internal lanes through
  internal junctions (``:J_3_0`` -> ``:J_20_0``);
* the movement conflict matrix, read from SUMO's own ``<request foes=..>``
  rows of the junction mapped through the connections' link indices (the
  ``linkIndex`` attribute at traffic lights; the request order of the
  junction's ``incLanes`` otherwise), never from a hand-written table.

Junctions that cannot be controlled (2 legs, 5+ legs, approaches not
separable into 4 quadrants, no straight or left movement) are listed with a
reason. Host-side only; nothing here is jittable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from sumo_shell.network import iter_net_elements, lane_allows_passenger

__all__ = [
    "N_MOVEMENTS",
    "STRAIGHT",
    "LEFT",
    "SIGNALIZED_TYPES",
    "PRIORITY_TYPES",
    "Movement",
    "LinkGroups",
    "ControlledJunction",
    "JunctionLayout",
    "load_junctions",
]

N_MOVEMENTS = 8  # 4 approach slots x {straight, left}
STRAIGHT, LEFT = 0, 1
SIGNALIZED_TYPES = frozenset({"traffic_light", "traffic_light_unregulated", "traffic_light_right_on_red"})
PRIORITY_TYPES = frozenset({"priority", "priority_stop", "right_before_left", "left_before_right", "allway_stop"})
_TURN = {"s": STRAIGHT, "l": LEFT, "L": LEFT}  # r, R free; t, T absent
_SLOT_TOLERANCE_DEG = 45.0
_ARM_TOLERANCE_DEG = 30.0  # segment ends closer than this belong to one road arm


@dataclass(frozen=True)
class Movement:
    """One controlled movement (approach slot x straight/left) of a junction.

    Attributes:
      index: ``2 * approach + turn``, in ``[0, 8)``.
      approach: slot of the incoming segment, in ``[0, 4)``.
      turn: ``STRAIGHT`` (0) or ``LEFT`` (1).
      from_edges: the incoming segments (usually one; more where an arm has
        separate turn-lane segments).
      to_edges: the outgoing segments it reaches.
      from_lanes: incoming lanes with a connection of this movement.
      link_indices: SUMO link indices of its connections (request rows).
      internal_lanes: internal lanes of all its connections, each chain in
        driving order (split internal lanes included).
      length_m: longest internal chain, metres (for occupancy cells).
    """

    index: int
    approach: int
    turn: int
    from_edges: tuple[str, ...]
    to_edges: tuple[str, ...]
    from_lanes: tuple[str, ...]
    link_indices: tuple[int, ...]
    internal_lanes: tuple[str, ...]
    length_m: float


@dataclass(frozen=True)
class LinkGroups:
    """Every passenger connection through a junction, grouped by (from edge, to edge): ``G`` groups.

    Right turns and U-turns are groups too (they share conflict areas with the
    controlled movements); the reservation of ``mtjax.intersection.reservation``
    works on these groups.

    Attributes:
      pairs: ``(G,)`` ``(from edge, to edge)``.
      movement: ``(G,) int32`` the controlled movement (``2 * slot + turn``) or -1 (right / U-turn).
      length_m: ``(G,) float32`` longest internal chain, metres.
      foe: ``(G, G) bool`` symmetric: some lane connection of one is a SUMO foe of one of the other.
      yields: ``(G, G) bool``: ``yields[a, b]`` some connection of ``a`` must yield to one of ``b``
        (SUMO's ``<request response=..>``).
      internal: internal lane id -> ``(group, offset of the lane along its chain m, chain length m)``.
      span_from, span_to: ``(G, G) float32``: ``[span_from[a, b], span_to[a, b]]`` metres along
        group ``a``'s internal path where it shares a conflict area with group ``b`` (from the
        internal lanes' shapes: centre lines within ``CONFLICT_GAP_M``; the whole path where
        SUMO lists a foe the shapes do not show).
    """

    pairs: tuple[tuple[str, str], ...]
    movement: np.ndarray
    length_m: np.ndarray
    foe: np.ndarray
    yields: np.ndarray
    internal: dict[str, tuple[int, float, float]]
    span_from: np.ndarray | None = None
    span_to: np.ndarray | None = None

    @property
    def n(self) -> int:
        return len(self.pairs)


@dataclass(frozen=True, eq=False)
class ControlledJunction:
    """A 3- or 4-way junction with its movements and conflict matrix.

    Attributes:
      id, type: SUMO junction id and type.
      x, y: position, metres.
      legs: road arms: passenger segment ends (in or out) grouped by bearing
        within 30 degrees, so both carriageways of a divided road are one leg.
      approaches: ``(4,)`` incoming segment ids per slot, ``()`` where empty.
      approach_bearing_deg: ``(4,)`` bearing each approach comes from
        (0 = east, counter-clockwise), ``nan`` where empty.
      movements: ``(8,)`` ``Movement`` or ``None`` where absent.
      movement_mask: ``(8,) bool`` movement present.
      conflicts: ``(8, 8) bool`` symmetric, zero diagonal; ``True`` where some
        connection of one movement is a SUMO foe of some connection of the other.
      lane_movements: incoming lane id -> movements it serves (sorted).
      edge_movement: (from edge, to edge) -> movement index (how a vehicle's
        route picks its movement; right turns and U-turns are not keys).
      internal_position: internal lane id -> (movement, offset of the lane's
        start along its chain in metres, chain length in metres).
      asymmetric_foes: movement pairs SUMO lists as foes one way only (the
        matrix is the OR of both ways).
      links: every passenger connection grouped by (from edge, to edge) (``LinkGroups``).
      tl_ids: the traffic-light programs controlling its connections (empty when unsignalized).
    """

    id: str
    type: str
    x: float
    y: float
    legs: int
    approaches: tuple[tuple[str, ...], ...]
    approach_bearing_deg: tuple[float, ...]
    movements: tuple[Movement | None, ...]
    movement_mask: np.ndarray
    conflicts: np.ndarray
    lane_movements: dict[str, tuple[int, ...]]
    edge_movement: dict[tuple[str, str], int]
    internal_position: dict[str, tuple[int, float, float]]
    asymmetric_foes: int = 0
    links: LinkGroups | None = None
    tl_ids: tuple[str, ...] = ()


@dataclass(frozen=True)
class JunctionLayout:
    """All candidate junctions of a network: controlled ones and the rest with reasons."""

    path: Path
    controlled: tuple[ControlledJunction, ...]
    uncontrolled: dict[str, str]  # junction id -> reason
    crossing_m: dict[tuple[str, str], float] = field(default_factory=dict)  # (from, to) edge -> internal path, m
    # internal lane that ends at an internal junction (a left turn's wait inside) -> (its length m, the internal
    # lanes whose vehicles it must let pass there: SUMO's ``intLanes`` of that internal junction, and the
    # approach lanes whose vehicles it must let pass: its ``incLanes`` other than the internal lane itself)
    internal_stops: dict[str, tuple[float, tuple[str, ...], tuple[str, ...]]] = field(default_factory=dict)

    def by_id(self) -> dict[str, ControlledJunction]:
        return {j.id: j for j in self.controlled}


@dataclass
class _Conn:
    frm: str
    to: str
    from_lane: int
    to_lane: int
    via: str | None
    direction: str
    link_index: int | None
    tl: str | None = None


def _shape_points(shape: str | None) -> np.ndarray:
    if not shape:
        return np.zeros((0, 2))
    return np.asarray([[float(v) for v in p.split(",")[:2]] for p in shape.split()], dtype=np.float64).reshape(-1, 2)


def _bearing_back(pts: np.ndarray) -> float | None:
    """Bearing (degrees, 0 = east, CCW) from the polyline's last point back along it.

    Walks back ~15 m so a short last polyline piece does not decide the bearing.
    """
    if len(pts) < 2:
        return None
    end = pts[-1]
    travelled, k = 0.0, len(pts) - 1
    while k > 0 and travelled < 15.0:
        travelled += float(np.hypot(*(pts[k] - pts[k - 1])))
        k -= 1
    d = pts[k] - end
    if not np.any(d):
        return None
    return math.degrees(math.atan2(d[1], d[0])) % 360.0


def _bearing_in(shape: str | None) -> float | None:
    """Where an incoming lane comes from, seen from the junction."""
    return _bearing_back(_shape_points(shape))


def _bearing_out(shape: str | None) -> float | None:
    """Where an outgoing lane goes to, seen from the junction."""
    return _bearing_back(_shape_points(shape)[::-1])


def _arms(bearings: dict[str, float]) -> list[list[str]]:
    """Groups segment ends into road arms: bearings closer than ``_ARM_TOLERANCE_DEG`` (circular)."""
    if not bearings:
        return []
    ids = sorted(bearings, key=lambda e: (bearings[e], e))
    angles = [bearings[e] for e in ids]
    gaps = [(angles[(k + 1) % len(ids)] - angles[k]) % 360.0 for k in range(len(ids))]
    if len(ids) == 1:
        return [ids]
    cuts = [k for k, g in enumerate(gaps) if g > _ARM_TOLERANCE_DEG]
    if not cuts:
        return [ids]
    arms, start = [], (cuts[-1] + 1) % len(ids)
    cur = []
    for step in range(len(ids)):
        k = (start + step) % len(ids)
        cur.append(ids[k])
        if k in cuts:
            arms.append(cur)
            cur = []
    return arms


def _circular_mean(angles: list[float]) -> float:
    r = np.deg2rad(np.asarray(angles))
    return math.degrees(math.atan2(np.sin(r).mean(), np.cos(r).mean())) % 360.0


def _assign_slots(bearings: dict) -> dict | None:
    """Puts approaches into 4 quadrant slots, CCW, the first anchored at slot 0.

    Tries each approach as the anchor of slot 0 and keeps the injective
    assignment with the smallest total angular error; ``None`` if every
    assignment collides or strays more than 45 degrees from its slot.
    """
    best, best_err = None, math.inf
    ids = sorted(bearings, key=lambda e: (bearings[e], e))
    for anchor in ids:
        base = bearings[anchor]
        slots, err = {}, 0.0
        for e in ids:
            rel = (bearings[e] - base) % 360.0
            s = int(round(rel / 90.0)) % 4
            dev = abs(((rel - 90.0 * s) + 180.0) % 360.0 - 180.0)
            slots[e] = s
            err += dev * dev
            if dev > _SLOT_TOLERANCE_DEG:
                err = math.inf
        if len(set(slots.values())) == len(slots) and err < best_err - 1e-9:
            best, best_err = slots, err
    return best


def _parse(path: Path):
    edges: dict[str, dict] = {}
    edge_to: dict[str, str] = {}  # every normal edge, passenger or not -> its end junction
    internal_len: dict[str, float] = {}
    internal_shape: dict[str, str] = {}
    junctions: dict[str, dict] = {}
    conns: list[_Conn] = []
    internal_next: dict[str, str] = {}  # internal lane -> the next internal lane of its chain
    stops: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {}  # lane before an internal junction -> its intLanes, incLanes
    for el in iter_net_elements(path):
        tag = el.tag
        if tag == "edge":
            lanes = el.findall("lane")
            if el.get("function") == "internal":
                for ln in lanes:
                    internal_len[ln.get("id")] = float(ln.get("length", 0.0))
                    internal_shape[ln.get("id")] = ln.get("shape", "")
            elif el.get("function") in (None, "normal"):
                edge_to[el.get("id")] = el.get("to")
                good = [ln for ln in lanes if lane_allows_passenger(ln.get("allow"), ln.get("disallow"))]
                if good:
                    edges[el.get("id")] = {
                        "from": el.get("from"),
                        "to": el.get("to"),
                        "lanes": {ln.get("id") for ln in good},
                        "shape": good[0].get("shape"),
                    }
        elif tag == "junction":
            if el.get("type") == "internal":
                foes = tuple((el.get("intLanes") or "").split())
                inc = (el.get("incLanes") or "").split()
                for lane in inc:
                    if lane.startswith(":"):
                        stops[lane] = (foes, tuple(x for x in inc if not x.startswith(":")))
            else:
                reqs = el.findall("request")
                requests = {int(r.get("index")): r.get("foes", "") for r in reqs}
                responses = {int(r.get("index")): r.get("response", "") for r in reqs}
                junctions[el.get("id")] = {
                    "type": el.get("type", "unknown"),
                    "x": float(el.get("x", 0.0)),
                    "y": float(el.get("y", 0.0)),
                    "incLanes": (el.get("incLanes") or "").split(),
                    "foes": requests,
                    "response": responses,
                }
        else:  # connection
            frm = el.get("from")
            if frm.startswith(":"):
                if el.get("via"):
                    internal_next[f"{frm}_{el.get('fromLane')}"] = el.get("via")
            else:
                li = el.get("linkIndex")
                conns.append(
                    _Conn(
                        frm,
                        el.get("to"),
                        int(el.get("fromLane")),
                        int(el.get("toLane")),
                        el.get("via"),
                        el.get("dir", ""),
                        None if li is None else int(li),
                        el.get("tl"),
                    )
                )
    internal_stops = {lane: (internal_len.get(lane, 0.0), foes, inc) for lane, (foes, inc) in stops.items()}
    return edges, edge_to, internal_len, junctions, conns, internal_next, internal_shape, internal_stops


def _request_indices(incoming: list[_Conn], inc_lanes: list[str]) -> dict[int, int]:
    """Connection (position in ``incoming``) -> request row of its junction.

    A connection with ``linkIndex`` (traffic light) uses it; otherwise SUMO's
    request order: the junction's ``incLanes`` in order, each lane's
    connections in file order.
    """
    out = {}
    order = {lane: k for k, lane in enumerate(inc_lanes)}
    ranked = sorted(range(len(incoming)), key=lambda i: (order.get(f"{incoming[i].frm}_{incoming[i].from_lane}", 1 << 30), i))
    for row, i in enumerate(ranked):
        c = incoming[i]
        out[i] = c.link_index if c.link_index is not None else row
    return out


def _is_foe(foes: dict[int, str], a: int, b: int) -> bool:
    row = foes.get(a)
    if not row or b >= len(row):
        return False
    return row[len(row) - 1 - b] == "1"  # SUMO writes link 0 as the rightmost bit


def why_none_controlled(layout: JunctionLayout) -> str:
    """Why ``layout`` has no controlled junction, in one clause (for the one-line errors)."""
    if not layout.uncontrolled:
        return "it has no signalized junction, and those are the junctions RVs control"
    items = sorted(layout.uncontrolled.items())
    shown = "; ".join(f"{j}: {reason}" for j, reason in items[:3])
    return f"{len(items)} candidate junction(s) left uncontrolled: {shown}" + ("; ..." if len(items) > 3 else "")


def load_junctions(
    path: str | Path, *, include_priority: bool = False, only: Iterable[str] | None = None
) -> JunctionLayout:
    """Reads the controllable junction layouts of a SUMO network.

    Args:
      path: ``.net.xml`` or ``.net.xml.gz``.
      include_priority: also take priority-type junctions (``PRIORITY_TYPES``)
        with 3 or 4 legs, not only signalized ones.
      only: if given, exactly these junction ids are the candidates, whatever
        their type (e.g. the formerly signalized junctions of an unsignalized
        copy of a network); an id the network lacks is listed as uncontrolled.

    Raises:
      NetworkError: file missing, malformed, or not a SUMO network.
    """
    path = Path(path)
    edges, edge_to, internal_len, junctions, conns, internal_next, internal_shape, internal_stops = _parse(path)
    types = SIGNALIZED_TYPES | (PRIORITY_TYPES if include_priority else frozenset())

    touching: dict[str, list[str]] = {}
    for e, d in edges.items():
        if d["from"] != d["to"]:
            touching.setdefault(d["to"], []).append(e)
            touching.setdefault(d["from"], []).append(e)
    conns_into: dict[str, list[_Conn]] = {}
    for c in conns:
        if c.frm in edge_to:
            conns_into.setdefault(edge_to[c.frm], []).append(c)
    controlled, uncontrolled = [], {}
    wanted = None if only is None else set(only)
    for jid in sorted(wanted - set(junctions)) if wanted is not None else ():
        uncontrolled[jid] = "no such junction in the network"
    for jid in sorted(junctions):
        j = junctions[jid]
        if (j["type"] not in types) if wanted is None else (jid not in wanted):
            continue
        near = {e: edges[e] for e in touching.get(jid, [])}
        result = _layout(jid, j, near, internal_len, conns_into.get(jid, []), internal_next, internal_shape)
        if isinstance(result, str):
            uncontrolled[jid] = result
        else:
            controlled.append(result)
    return JunctionLayout(
        path=path, controlled=tuple(controlled), uncontrolled=uncontrolled,
        crossing_m=_crossing_lengths(conns, internal_len, internal_next), internal_stops=internal_stops,
    )


def _crossing_lengths(conns, internal_len, internal_next) -> dict[tuple[str, str], float]:
    """Metres driven inside junctions between two normal edges (shortest lane pair; 0 without internal lanes)."""
    out: dict[tuple[str, str], float] = {}
    for c in conns:
        total, lane, seen = 0.0, c.via, set()
        while lane is not None and lane not in seen:
            seen.add(lane)
            total += internal_len.get(lane, 0.0)
            lane = internal_next.get(lane)
        key = (c.frm, c.to)
        out[key] = min(out.get(key, total), total)
    return out


def _layout(jid, j, edges, internal_len, incoming, internal_next, internal_shape=None) -> ControlledJunction | str:
    """One junction's layout, or the reason it is not controlled.

    ``edges`` holds the passenger segments touching the junction, ``incoming``
    every connection from a normal edge into it.
    """
    ends: dict[str, float] = {}  # "in:<edge>" / "out:<edge>" -> bearing
    for e, d in edges.items():
        if d["from"] == d["to"]:
            continue
        for side, key, fn in (("in", "to", _bearing_in), ("out", "from", _bearing_out)):
            if d[key] == jid:
                bearing = fn(d["shape"])
                if bearing is None:
                    return f"segment {e} has no usable shape"
                ends[f"{side}:{e}"] = bearing
    arms = _arms(ends)
    legs = len(arms)
    if legs < 3:
        return f"{legs} legs (need 3 or 4)"
    if legs > 4:
        return f"{legs} legs (5+ legs are not controlled)"
    arm_in = {}  # arm number -> its incoming segments
    arm_bearing = {}
    for k, arm in enumerate(arms):
        inc = sorted(x[3:] for x in arm if x.startswith("in:"))
        if inc:
            arm_in[k] = inc
            arm_bearing[k] = _circular_mean([ends[f"in:{e}"] for e in inc])
    slot_of_arm = _assign_slots(arm_bearing)
    if slot_of_arm is None:
        return "approaches not separable into 4 quadrants"
    slots = {e: slot_of_arm[k] for k, inc in arm_in.items() for e in inc}

    # Request rows count every connection into the junction, passenger or not.
    rows = _request_indices(incoming, j["incLanes"])

    groups: dict[int, list[int]] = {}
    for i, c in enumerate(incoming):
        if c.frm not in slots or c.to not in edges:
            continue
        if f"{c.frm}_{c.from_lane}" not in edges[c.frm]["lanes"] or f"{c.to}_{c.to_lane}" not in edges[c.to]["lanes"]:
            continue
        turn = _TURN.get(c.direction)
        if turn is None:
            continue
        groups.setdefault(2 * slots[c.frm] + turn, []).append(i)
    if not groups:
        return "no controllable (straight or left) movement"

    movements: list[Movement | None] = [None] * 8
    lane_movements: dict[str, set[int]] = {}
    edge_movement: dict[tuple[str, str], int] = {}
    internal_position: dict[str, tuple[int, float, float]] = {}
    for m, idx in sorted(groups.items()):
        chains = []
        for i in idx:
            c = incoming[i]
            chain, lane = [], c.via
            while lane is not None and lane not in chain:
                chain.append(lane)
                lane = internal_next.get(lane)
            chains.append(chain)
            lane_movements.setdefault(f"{c.frm}_{c.from_lane}", set()).add(m)
            edge_movement[(c.frm, c.to)] = m
        lengths = [sum(internal_len.get(ln, 0.0) for ln in ch) for ch in chains]
        for ch, total in zip(chains, lengths):
            off = 0.0
            for ln in ch:
                internal_position.setdefault(ln, (m, off, total))
                off += internal_len.get(ln, 0.0)
        movements[m] = Movement(
            index=m,
            approach=m // 2,
            turn=m % 2,
            from_edges=tuple(sorted({incoming[i].frm for i in idx})),
            to_edges=tuple(sorted({incoming[i].to for i in idx})),
            from_lanes=tuple(sorted({f"{incoming[i].frm}_{incoming[i].from_lane}" for i in idx})),
            link_indices=tuple(sorted(rows[i] for i in idx)),
            internal_lanes=tuple(ln for ch in chains for ln in ch),
            length_m=max(lengths) if lengths else 0.0,
        )

    raw = np.zeros((8, 8), dtype=bool)
    for a in range(8):
        for b in range(8):
            if a == b or movements[a] is None or movements[b] is None:
                continue
            raw[a, b] = any(_is_foe(j["foes"], la, lb) for la in movements[a].link_indices for lb in movements[b].link_indices)
    conflicts = raw | raw.T
    asym = int(np.triu(raw != raw.T).sum())
    links = _link_groups(j, edges, incoming, rows, internal_len, internal_next, edge_movement, internal_shape or {})
    approaches: list[tuple[str, ...]] = [()] * 4
    bearing_out = [float("nan")] * 4
    for k, s in slot_of_arm.items():
        approaches[s] = tuple(arm_in[k])
        bearing_out[s] = arm_bearing[k]
    return ControlledJunction(
        id=jid,
        type=j["type"],
        x=j["x"],
        y=j["y"],
        legs=legs,
        approaches=tuple(approaches),
        approach_bearing_deg=tuple(bearing_out),
        movements=tuple(movements),
        movement_mask=np.array([m is not None for m in movements], dtype=bool),
        conflicts=conflicts,
        lane_movements={k: tuple(sorted(v)) for k, v in sorted(lane_movements.items())},
        edge_movement=edge_movement,
        internal_position=internal_position,
        asymmetric_foes=asym,
        links=links,
        tl_ids=tuple(sorted({c.tl for c in incoming if c.tl})),
    )


def _chain(via: str | None, internal_next: dict[str, str]) -> list[str]:
    chain, lane = [], via
    while lane is not None and lane not in chain:
        chain.append(lane)
        lane = internal_next.get(lane)
    return chain


CONFLICT_GAP_M = 2.5  # two internal paths closer than this (centre lines) share a conflict area


def _chain_points(chain: list[str], internal_shape: dict[str, str], internal_len: dict[str, float]) -> np.ndarray:
    """``(K, 3)`` points along an internal chain, about every metre: x, y, metres from the chain's start."""
    out, base = [], 0.0
    for ln in chain:
        pts = _shape_points(internal_shape.get(ln))
        if len(pts) < 2:
            base += internal_len.get(ln, 0.0)
            continue
        seg = np.hypot(*np.diff(pts, axis=0).T)
        total = float(seg.sum())
        scale = internal_len.get(ln, total) / total if total > 0 else 1.0
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        s = np.linspace(0.0, total, max(int(total) + 2, 2))
        out.append(np.column_stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1]), base + s * scale]))
        base += internal_len.get(ln, total)
    return np.concatenate(out) if out else np.zeros((0, 3))


def _conflict_span(pa: np.ndarray, pb: np.ndarray, gap_m: float) -> tuple[float, float, float, float] | None:
    """Where two paths come within ``gap_m``: ``(a0, a1, b0, b1)`` metres along each, or None."""
    if len(pa) == 0 or len(pb) == 0:
        return None
    d = np.hypot(pa[:, None, 0] - pb[None, :, 0], pa[:, None, 1] - pb[None, :, 1])
    close = d < gap_m
    if not close.any():
        return None
    ia, ib = np.nonzero(close)
    return float(pa[ia, 2].min()), float(pa[ia, 2].max()), float(pb[ib, 2].min()), float(pb[ib, 2].max())


def _link_groups(j, edges, incoming, rows, internal_len, internal_next, edge_movement, internal_shape) -> LinkGroups:
    """All passenger connections of one junction grouped by (from edge, to edge), with SUMO's foes and responses."""
    members: dict[tuple[str, str], list[int]] = {}
    for i, c in enumerate(incoming):
        if c.frm not in edges or c.to not in edges:
            continue
        if f"{c.frm}_{c.from_lane}" not in edges[c.frm]["lanes"] or f"{c.to}_{c.to_lane}" not in edges[c.to]["lanes"]:
            continue
        members.setdefault((c.frm, c.to), []).append(i)
    pairs = tuple(sorted(members))
    g = len(pairs)
    foe = np.zeros((g, g), bool)
    yields = np.zeros((g, g), bool)
    group_rows = [[rows[i] for i in members[p]] for p in pairs]
    for a in range(g):
        for b in range(g):
            if a == b:
                continue
            foe[a, b] = any(_is_foe(j["foes"], la, lb) for la in group_rows[a] for lb in group_rows[b])
            yields[a, b] = any(_is_foe(j["response"], la, lb) for la in group_rows[a] for lb in group_rows[b])
    foe = foe | foe.T
    internal: dict[str, tuple[int, float, float]] = {}
    length = np.zeros(g, np.float32)
    for k, p in enumerate(pairs):
        for i in members[p]:
            chain = _chain(incoming[i].via, internal_next)
            total = sum(internal_len.get(ln, 0.0) for ln in chain)
            length[k] = max(length[k], total)
            off = 0.0
            for ln in chain:
                internal.setdefault(ln, (k, off, total))
                off += internal_len.get(ln, 0.0)
    movement = np.asarray([edge_movement.get(p, -1) for p in pairs], np.int32)
    # conflict areas: where SUMO's foes' internal paths meet (whole paths where the geometry shows none)
    span_from = np.zeros((g, g), np.float32)
    span_to = np.repeat(length[:, None], g, axis=1).astype(np.float32)
    paths = {k: [(incoming[i].frm, incoming[i].from_lane, _chain_points(_chain(incoming[i].via, internal_next), internal_shape, internal_len))
                 for i in members[p]] for k, p in enumerate(pairs)}  # fmt: skip
    for a in range(g):
        for b in range(a + 1, g):
            if not foe[a, b]:
                continue
            spans = []
            for fa, la, pa in paths[a]:
                for fb, lb, pb in paths[b]:
                    if (fa, la) == (fb, lb):
                        continue  # the same incoming lane: car-following, not a crossing
                    hit = _conflict_span(pa, pb, CONFLICT_GAP_M)
                    if hit is not None:
                        spans.append(hit)
            if spans:
                sp = np.asarray(spans)
                span_from[a, b], span_to[a, b] = sp[:, 0].min(), sp[:, 1].max()
                span_from[b, a], span_to[b, a] = sp[:, 2].min(), sp[:, 3].max()
    return LinkGroups(pairs, movement, length, foe, yields, internal, span_from, span_to)
