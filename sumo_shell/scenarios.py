"""Mixed-traffic demand scenarios: spawn/sink pairs, SUMO routes, RV/HV types.

A scenario is a typed, frozen config; ``build_scenario`` turns it into a route
file and a ``.sumocfg`` deterministically (same config and seed: byte-identical
files). Routes are SUMO's own: ``duarouter`` computes one fastest free-flow
route per reachable (spawn, sink) pair; routes that would use a connection the
segment graph does not hold (a U-turn, a bike-only link) are dropped and
counted, so every vehicle's route is one the kernels can reason about.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from mtjax.files import write_text_atomic
from sumo_shell.network import RoadNetwork
from sumo_shell.tools import run_tool

__all__ = [
    "ScenarioError",
    "TimeOfDay",
    "TIMES_OF_DAY",
    "VehicleTypes",
    "ScenarioConfig",
    "BuiltScenario",
    "scenario_config",
    "choose_low_rv_spawns",
    "pair_routes",
    "build_scenario",
]


class ScenarioError(ValueError):
    """Bad scenario input (unknown name, rate out of range, no border segment...)."""


@dataclass(frozen=True)
class TimeOfDay:
    """Demand shape of one time of day.

    Attributes:
      name: ``morning`` (10AM), ``evening`` (5:30PM rush) or ``night`` (10PM).
      veh_per_hour_per_lane: base inflow of a spawn segment per lane, veh/h.
      west_weight: multiplier for spawns west of the network's centre
        (the morning commute flows in from one side).
      east_weight: multiplier for spawns east of the centre.
      busy_weight: multiplier for the designated busy (low-RV) spawn segments.
    """

    name: str
    veh_per_hour_per_lane: float
    west_weight: float = 1.0
    east_weight: float = 1.0
    busy_weight: float = 1.0


TIMES_OF_DAY: dict[str, TimeOfDay] = {
    "morning": TimeOfDay("morning", 220.0, west_weight=1.4),
    "evening": TimeOfDay("evening", 300.0, east_weight=1.3, busy_weight=1.5),
    "night": TimeOfDay("night", 90.0),
}


@dataclass(frozen=True)
class VehicleTypes:
    """SUMO vehicle types. RVs drive without driver imperfection (Krauss sigma 0,
    shorter reaction tau); HVs use SUMO's default Krauss human model (sigma 0.5).

    ``speed_factor_max``: None leaves SUMO's default speed factor distribution (each driver
    draws ``normc(1, 0.1, 0.2, 2)`` times the limit); a number cuts that distribution there
    (``normc(1, 0.1, 0.2, max)``, every type), an explicit physics choice: at 1.25 no driver
    exceeds the bound the phase controller's reservation assumes (``speed_factor_cap``).
    """

    rv_id: str = "rv"
    hv_id: str = "hv"
    accel: float = 2.6  # m/s^2
    decel: float = 4.5  # m/s^2
    rv_sigma: float = 0.0
    hv_sigma: float = 0.5
    rv_tau: float = 1.0  # s
    hv_tau: float = 1.0  # s
    length_m: float = 5.0
    min_gap_m: float = 2.5
    speed_factor_max: float | None = None

    def __post_init__(self) -> None:
        m = self.speed_factor_max
        if m is not None and not (1.0 <= m <= 2.0):
            raise ScenarioError(f"speed factor max must be in [1, 2] (SUMO's cutoff is 2), got {m}")

    def xml(self) -> str:
        common = f'vClass="passenger" accel="{self.accel}" decel="{self.decel}" length="{self.length_m}" minGap="{self.min_gap_m}" carFollowModel="Krauss"'
        if self.speed_factor_max is not None:
            common += f' speedFactor="normc(1,0.1,0.2,{self.speed_factor_max:g})"'
        return (
            f'    <vType id="{self.rv_id}" {common} sigma="{self.rv_sigma}" tau="{self.rv_tau}" color="0,200,255"/>\n'
            f'    <vType id="{self.hv_id}" {common} sigma="{self.hv_sigma}" tau="{self.hv_tau}" color="255,200,0"/>\n'
        )


@dataclass(frozen=True)
class ScenarioConfig:
    """Everything that defines a demand; frozen and hashable.

    Attributes:
      time_of_day: one of ``TIMES_OF_DAY``.
      spawn_rv_rate: probability a spawned vehicle is an RV, in [0, 1].
      low_rv_rate: RV probability at the low-RV spawn segments, in [0, 1].
      low_rv_spawns: SUMO edge ids of the low-RV (busy) spawn segments; empty
        means "choose per network" with ``choose_low_rv_spawns``.
      departure_window_s: vehicles depart in [0, departure_window_s).
      demand_scale: multiplies every inflow.
      seed: seeds departures, destinations and vehicle types.
      vtypes: the RV / HV vehicle types.
    """

    time_of_day: TimeOfDay = TIMES_OF_DAY["evening"]
    spawn_rv_rate: float = 0.55
    low_rv_rate: float = 0.20
    low_rv_spawns: tuple[str, ...] = ()
    departure_window_s: float = 1000.0
    demand_scale: float = 1.0
    seed: int = 0
    vtypes: VehicleTypes = field(default_factory=VehicleTypes)

    def __post_init__(self) -> None:
        for name in ("spawn_rv_rate", "low_rv_rate"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0) or v != v:
                raise ScenarioError(f"{name.replace('_', '-')} must be in [0, 1], got {v}")
        if self.departure_window_s <= 0:
            raise ScenarioError(f"departure window must be > 0 s, got {self.departure_window_s}")
        if self.demand_scale < 0:
            raise ScenarioError(f"demand scale must be >= 0, got {self.demand_scale}")

    @property
    def name(self) -> str:
        return self.time_of_day.name

    def to_dict(self) -> dict:
        """The fields as plain data (a route file's header); ``speed_factor_max`` only where set, so the
        files of SUMO's own speed factors read as before the option."""
        d = asdict(self)
        if d["vtypes"].get("speed_factor_max") is None:
            del d["vtypes"]["speed_factor_max"]
        return d


def scenario_config(name: str, **overrides) -> ScenarioConfig:
    """The named scenario with overrides; raises ScenarioError for an unknown name."""
    if name not in TIMES_OF_DAY:
        raise ScenarioError(f"unknown scenario {name!r}; choose from {', '.join(TIMES_OF_DAY)}")
    return ScenarioConfig(time_of_day=TIMES_OF_DAY[name], **overrides)


def _spawn_ids(net: RoadNetwork) -> list[str]:
    ids = [net.segment_ids[i] for i in np.flatnonzero(net.is_spawn)]
    if not ids:
        raise ScenarioError(f"{net.path.name}: the network has no border (spawn) segment")
    return ids


def _sink_ids(net: RoadNetwork) -> list[str]:
    ids = [net.segment_ids[i] for i in np.flatnonzero(net.is_sink)]
    if not ids:
        raise ScenarioError(f"{net.path.name}: the network has no border (sink) segment")
    return ids


def _spawn_weights(net: RoadNetwork, tod: TimeOfDay, spawns: list[str], busy: set[str]) -> np.ndarray:
    """Relative inflow of each spawn: lanes x side-of-town weight x busy weight."""
    centre_x = np.median(np.concatenate([s[:, 0] for s in net.shapes if len(s)]))
    lanes = np.asarray(net.graph.lanes)  # one host copy, not one device slice per spawn
    w = np.array([float(lanes[net.index[e]]) for e in spawns])
    for k, e in enumerate(spawns):
        shape = net.shapes[net.index[e]]
        x0 = shape[0, 0] if len(shape) else centre_x
        w[k] *= tod.west_weight if x0 < centre_x else tod.east_weight
        if e in busy:
            w[k] *= tod.busy_weight
    return w


def choose_low_rv_spawns(
    net: RoadNetwork,
    *,
    spawn_rv_rate: float,
    low_rv_rate: float = 0.2,
    target: float | None = None,
    tod: TimeOfDay = TIMES_OF_DAY["evening"],
) -> tuple[str, ...]:
    """Picks the busy, low-RV spawn segments of a network.

    Candidates are spawn segments ranked by capacity (lanes x speed, then id);
    each is taken if the expected network RV share under the
    evening demand still stays >= ``target`` (default ``spawn_rv_rate - 0.05``, the
    paper's surplus), so RVs stay in surplus as route selection requires.
    """
    spawns = _spawn_ids(net)
    target = spawn_rv_rate - 0.05 if target is None else target
    lanes = np.asarray(net.graph.lanes)
    speed = np.asarray(net.graph.speed)
    ranked = sorted(spawns, key=lambda e: (-lanes[net.index[e]] * speed[net.index[e]], e))
    chosen: list[str] = []
    for cand in ranked:
        trial = set(chosen) | {cand}
        w = _spawn_weights(net, tod, spawns, trial)
        is_low = np.array([e in trial for e in spawns])
        share = (w * np.where(is_low, low_rv_rate, spawn_rv_rate)).sum() / w.sum()
        if share + 1e-9 < target:
            continue  # too big a share of the demand: try the next, smaller spawn
        chosen.append(cand)
    return tuple(chosen)


@dataclass(frozen=True)
class PairRoutes:
    """SUMO routes between spawn and sink segments.

    Attributes:
      routes: ``(spawn, sink) -> tuple of edge ids`` for every routable pair.
      n_pairs: candidate pairs (spawn != reverse of sink).
      dropped_unreachable: pairs SUMO found no route for.
      dropped_not_in_graph: routes using a connection the graph lacks.
    """

    routes: dict[tuple[str, str], tuple[str, ...]]
    n_pairs: int
    dropped_unreachable: int
    dropped_not_in_graph: int


def pair_routes(net: RoadNetwork, *, workdir: Path | None = None) -> PairRoutes:
    """One duarouter route per reachable (spawn, sink) pair; cached next to nothing."""
    spawns, sinks = _spawn_ids(net), _sink_ids(net)
    pairs = []
    for s in spawns:
        for t in sinks:
            a, b = net.index[s], net.index[t]
            if net.from_junction[a] == net.to_junction[b] and net.to_junction[a] == net.from_junction[b]:
                continue  # the same road back out: a U-turn trip
            if s != t:
                pairs.append((s, t))
    tmp = Path(tempfile.mkdtemp(prefix="mtjax_routes_", dir=workdir))
    try:
        trips = tmp / "pairs.trips.xml"
        with open(trips, "w") as fh:
            fh.write("<routes>\n")
            for k, (s, t) in enumerate(pairs):
                fh.write(f'    <trip id="p{k}" depart="0" from="{s}" to="{t}"/>\n')
            fh.write("</routes>\n")
        out = tmp / "pairs.rou.xml"
        run_tool(
            "duarouter",
            ["-n", str(net.path), "--route-files", str(trips), "-o", str(out), "--ignore-errors", "true",
             "--no-warnings", "true", "--no-step-log", "true", "--routing-threads", "1", "--write-license", "false"],
        )  # fmt: skip
        found: dict[str, tuple[str, ...]] = {}
        for veh in ET.parse(out).getroot().iter("vehicle"):
            route = veh.find("route")
            if route is not None:
                found[veh.get("id")] = tuple(route.get("edges").split())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    arcs = set(zip(np.asarray(net.graph.senders).tolist(), np.asarray(net.graph.receivers).tolist()))
    routes: dict[tuple[str, str], tuple[str, ...]] = {}
    not_in_graph = 0
    for k, pair in enumerate(pairs):
        edges = found.get(f"p{k}")
        if edges is None:
            continue
        idx = [net.index.get(e, -1) for e in edges]
        if min(idx) < 0 or any((a, b) not in arcs for a, b in zip(idx[:-1], idx[1:])):
            not_in_graph += 1
            continue
        routes[pair] = edges
    return PairRoutes(routes, len(pairs), len(pairs) - len(found), not_in_graph)


@dataclass(frozen=True)
class BuiltScenario:
    """Files of a built scenario and what went into them."""

    sumocfg: Path
    routes_file: Path
    net_file: Path
    config: ScenarioConfig
    n_vehicles: int
    n_rv: int
    expected_rv_share: float
    low_rv_spawns: tuple[str, ...]
    pairs: int
    dropped_unreachable: int
    dropped_not_in_graph: int

    def info(self) -> dict:
        d = {k: (str(v) if isinstance(v, Path) else v) for k, v in self.__dict__.items() if k != "config"}
        d["config"] = self.config.to_dict()
        return d


def build_scenario(net: RoadNetwork, config: ScenarioConfig, out_dir: str | Path, *, end_s: int | None = None) -> BuiltScenario:
    """Writes ``<name>.rou.xml`` and ``<name>.sumocfg`` for ``config`` into ``out_dir``.

    Departures per spawn are a Poisson process of rate
    ``veh_per_hour_per_lane * lanes * weight * demand_scale``; each vehicle goes to a
    sink drawn uniformly among the sinks its spawn can reach, and is an RV with
    probability ``spawn_rv_rate`` (``low_rv_rate`` at low-RV spawns).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for e in config.low_rv_spawns:
        if e not in net.index:
            raise ScenarioError(f"low-RV spawn {e!r} is not a segment of {net.path.name}")
    border = _spawn_ids(net) if config.low_rv_spawns else []
    not_spawn = [e for e in config.low_rv_spawns if e not in border]
    if not_spawn:  # a choice that would change nothing: no vehicle departs there
        raise ScenarioError(f"low-RV spawn {not_spawn[0]!r} is not a spawn segment of {net.path.name} (spawns: "
                            f"{', '.join(border[:8])}{', ...' if len(border) > 8 else ''})")  # fmt: skip
    busy = config.low_rv_spawns or choose_low_rv_spawns(
        net, spawn_rv_rate=config.spawn_rv_rate, low_rv_rate=config.low_rv_rate
    )
    if not config.low_rv_spawns:
        config = replace(config, low_rv_spawns=busy)
    pr = pair_routes(net)
    if not pr.routes:
        raise ScenarioError(f"{net.path.name}: no spawn segment can reach any sink")
    spawns = sorted({s for s, _ in pr.routes})
    sinks_of = {s: sorted(t for (a, t) in pr.routes if a == s) for s in spawns}
    weights = _spawn_weights(net, config.time_of_day, spawns, set(busy))
    rng = np.random.default_rng(config.seed)
    vehicles = []  # (depart, spawn, sink, is_rv)
    for k, s in enumerate(spawns):
        rate = config.time_of_day.veh_per_hour_per_lane * weights[k] * config.demand_scale / 3600.0
        if rate <= 0:
            continue
        n = rng.poisson(rate * config.departure_window_s)
        departs = np.sort(rng.uniform(0.0, config.departure_window_s, size=n))
        dests = rng.integers(0, len(sinks_of[s]), size=n)
        # the low-RV spawns draw fewer RVs, never more: at a spawn rate below low_rv_rate they draw it too
        p_rv = min(config.low_rv_rate, config.spawn_rv_rate) if s in busy else config.spawn_rv_rate
        rv = rng.random(n) < p_rv
        vehicles.extend((float(d), s, sinks_of[s][j], bool(r)) for d, j, r in zip(departs, dests, rv))
    vehicles.sort(key=lambda v: (v[0], v[1], v[2]))
    used = sorted({(s, t) for _, s, t, _ in vehicles})
    route_id = {p: f"r{k}" for k, p in enumerate(used)}
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', "<!-- mtjax scenario: " + json.dumps(config.to_dict(), sort_keys=True).replace("--", "- -") + " -->", "<routes>"]
    lines.append(config.vtypes.xml().rstrip("\n"))
    for p in used:
        lines.append(f'    <route id="{route_id[p]}" edges="{" ".join(pr.routes[p])}"/>')
    for k, (d, s, t, rv) in enumerate(vehicles):
        vt = config.vtypes.rv_id if rv else config.vtypes.hv_id
        lines.append(
            f'    <vehicle id="v{k}" type="{vt}" route="{route_id[(s, t)]}" depart="{d:.2f}" departLane="best" departSpeed="max"/>'
        )
    lines.append("</routes>\n")
    name = config.name
    routes_file = out / f"{name}.rou.xml"
    write_text_atomic(routes_file, "\n".join(lines))
    end = int(end_s if end_s is not None else config.departure_window_s + 600)
    cfg = f"""<?xml version="1.0" encoding="UTF-8"?>
<configuration>
    <input>
        <net-file value="{Path(net.path).resolve()}"/>
        <route-files value="{routes_file.name}"/>
    </input>
    <time>
        <begin value="0"/>
        <end value="{end}"/>
        <step-length value="1"/>
    </time>
    <processing>
        <time-to-teleport value="300"/>
        <collision.action value="warn"/>
        <ignore-route-errors value="true"/>
    </processing>
    <random_number>
        <seed value="{config.seed}"/>
    </random_number>
    <report>
        <no-step-log value="true"/>
        <no-warnings value="true"/>
    </report>
</configuration>
"""
    sumocfg = out / f"{name}.sumocfg"
    write_text_atomic(sumocfg, cfg)
    n_rv = sum(1 for v in vehicles if v[3])
    w_all = _spawn_weights(net, config.time_of_day, spawns, set(busy))
    p_all = np.array([min(config.low_rv_rate, config.spawn_rv_rate) if s in busy else config.spawn_rv_rate for s in spawns])
    return BuiltScenario(
        sumocfg=sumocfg,
        routes_file=routes_file,
        net_file=Path(net.path),
        config=config,
        n_vehicles=len(vehicles),
        n_rv=n_rv,
        expected_rv_share=float((w_all * p_all).sum() / w_all.sum()),
        low_rv_spawns=busy,
        pairs=pr.n_pairs,
        dropped_unreachable=pr.dropped_unreachable,
        dropped_not_in_graph=pr.dropped_not_in_graph,
    )
