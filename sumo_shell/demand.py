"""A user's own SUMO demand: route files or a ``.sumocfg``, checked against the network, RVs drawn per vehicle.

A :class:`UserDemand` names route files (``<vehicle>``, ``<trip>``, ``<flow>``,
``<route>``, ``<vType>``; plain or gzipped) and optional additional files,
with a time window. :func:`check_demand` reads them once and refuses, with one
line, what SUMO would silently drop or misread, or stop on once the run has begun: a
file that is not SUMO routes XML, edges the network lacks (the first few ids and
how many), departures out of order, a repeated vehicle / flow / vType / route
id, a ``type=`` or ``route=`` no file defines, ``--rv-types`` the files do not
define, an empty window. :func:`demand_sumocfg` writes the
``.sumocfg`` that runs them on a (possibly unsignalized) network.

Which vehicles are RVs is an :class:`RvRule`, applied by the session as
vehicles depart: a vehicle whose type is one of ``types`` is an RV; with a
``share``, every other passenger car is an RV when a seeded hash of its id
falls below ``share``, the same draw for every method of a comparison (same
ids, same seed). A drawn RV keeps its own type's car-following parameters
(``params="keep"``: SUMO copies its type to ``<type>@rv``) or takes mtjax's RV
type (``params="mtjax"``). Bicycles, trucks, buses and pedestrians stay as
they are and count as HVs where they share a road with cars.
"""

from __future__ import annotations

import gzip
import hashlib
import math
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from mtjax.files import file_sha256, write_text_atomic
from sumo_shell.network import RoadNetwork, open_xml

__all__ = ["DemandError", "UserDemand", "RvRule", "DemandCheck", "check_demand", "demand_sumocfg", "read_sumocfg",
           "parse_demand_label", "user_run", "key_fields", "RV_SUFFIX", "RV_PARAMS", "PASSENGER_CLASSES"]  # fmt: skip

RV_SUFFIX = "@rv"
RV_PARAMS = ("keep", "mtjax")
PASSENGER_CLASSES = frozenset({"passenger", "private", "taxi", "evehicle"})  # classes a drawn RV may come from


class DemandError(ValueError):
    """A route file, sumocfg or RV choice that cannot be used (reported as one line)."""


@dataclass(frozen=True)
class UserDemand:
    """A user's demand.

    Attributes:
      routes: route files (absolute paths).
      additional: additional files (vTypes, detectors, programs) to load with them.
      begin_s, end_s: the simulated window, s (``end_s`` None: as long as the command runs).
      rv_types: vehicle types that are RVs as they are.
      rv_params: ``keep`` (drawn RVs keep their type's parameters) or ``mtjax`` (they take mtjax's RV type).
      rv_share: the share of passenger cars drawn as RVs, when the command fixes it (else its RV rate).
    """

    routes: tuple[str, ...]
    additional: tuple[str, ...] = ()
    begin_s: float = 0.0
    end_s: float | None = None
    rv_types: tuple[str, ...] = ()
    rv_params: str = "keep"
    rv_share: float | None = None

    def label(self) -> str:
        """A short name for tables: the first route file's stem (and how many more)."""
        first = Path(self.routes[0]).name.split(".")[0]
        return first + (f"+{len(self.routes) - 1}" if len(self.routes) > 1 else "")

    def identity(self) -> dict:
        """What identifies the demand in a job key: file contents, not paths."""
        return {
            "routes": [file_sha256(p)[:16] for p in self.routes],
            "additional": [file_sha256(p)[:16] for p in self.additional],
            "begin_s": self.begin_s, "end_s": self.end_s, "rv_types": list(self.rv_types), "rv_params": self.rv_params,
            "rv_share": self.rv_share,
        }  # fmt: skip


@dataclass(frozen=True)
class RvRule:
    """Which vehicles are RVs (applied by ``SumoSession`` as they depart).

    Attributes:
      types: vehicle types that are RVs as they are.
      share: probability that another passenger car is drawn as an RV; None: no draw.
      seed: seed of the draw (with the vehicle id).
      params: ``keep`` or ``mtjax`` (see the module docstring).
    """

    types: frozenset[str] = frozenset({"rv"})
    share: float | None = None
    seed: int = 0
    params: str = "keep"

    def drawn(self, vehicle_id: str) -> bool:
        """The seeded per-vehicle draw: the same id and seed give the same answer in every run."""
        if not self.share:
            return False
        h = hashlib.blake2b(f"{self.seed}:{vehicle_id}".encode(), digest_size=8).digest()
        return int.from_bytes(h, "big") / 2.0**64 < self.share


@dataclass(frozen=True)
class DemandCheck:
    """What :func:`check_demand` found in the files."""

    vehicles: int
    trips: int
    flows: int
    types: dict[str, str] = field(default_factory=dict)  # type id -> vClass ("" if unset)
    first_depart_s: float | None = None
    last_depart_s: float | None = None


DEPART_KEYWORDS = frozenset({"triggered", "containerTriggered", "now", "split", "begin"})  # SUMO's non-numeric departs
MAX_WINDOW_S = 10_000_000.0  # the --steps cap: about 116 days of 1 s steps


def _seconds(text: str) -> float:
    """A SUMO time: seconds, or ``[[d:]h:]m:s``; ValueError if neither."""
    parts = [float(v) for v in text.split(":")]
    if len(parts) > 4:
        raise ValueError(text)
    return float(sum(v * u for v, u in zip(reversed(parts), (1.0, 60.0, 3600.0, 86400.0))))


def _time(text: str | None, where: str, *, keywords: frozenset[str] = frozenset(), close: str = "") -> float | None:
    """A time attribute in seconds (None: absent or one of ``keywords``); anything else that is not a
    finite time >= 0 (``nan``, ``-5``, ``abc``) is a :class:`DemandError` naming ``where``."""
    if text is None or text.strip() in keywords:
        return None
    try:
        value = _seconds(text.strip())
    except ValueError:
        value = float("nan")
    if not math.isfinite(value) or value < 0:
        raise DemandError(f"{where}=\"{text}\"{close} is not a time in seconds >= 0"
                          + (f" nor one of {', '.join(sorted(keywords))}" if keywords else ""))
    return value


def _depart(text: str | None, where: str = "depart") -> float | None:
    return _time(text, where, keywords=DEPART_KEYWORDS)


SUMO_TYPES = frozenset({"DEFAULT_VEHTYPE", "DEFAULT_PEDTYPE", "DEFAULT_BIKETYPE", "DEFAULT_CONTAINERTYPE",
                        "DEFAULT_TAXITYPE", "DEFAULT_RAILTYPE"})  # types SUMO defines itself
_NAMESPACE = {"vehicle": "vehicle", "trip": "vehicle", "flow": "flow", "vType": "vType",
              "vTypeDistribution": "vType", "route": "route", "routeDistribution": "route"}


def _note_ids(file: str, tag: str, el, defined: dict, refs: dict, *, in_vehicle: bool = False) -> None:
    """Records ``el``'s id in its SUMO namespace (a repeat is a DemandError) and the type / route it names.

    ``in_vehicle``: ``el`` sits inside a vehicle, trip or flow; SUMO ignores the id of such a route.
    """
    namespace, vid = _NAMESPACE.get(tag), el.get("id")
    if namespace == "route" and in_vehicle:
        return
    if namespace is not None and vid is not None:
        seen = defined[namespace]
        if vid in seen:
            where = "twice in " + file if seen[vid] == file else f"in {seen[vid]} and {file}"
            raise DemandError(f"{tag} id {vid!r} is defined {where}; SUMO refuses a repeated id: rename one")
        seen[vid] = file
    if namespace in ("vehicle", "flow"):
        for attr in ("type", "route"):
            ref = el.get(attr)
            if ref is not None:
                refs[attr].setdefault(ref, f"{file}: <{tag} id={vid!r}>")


def check_demand(demand: UserDemand, network: RoadNetwork) -> DemandCheck:
    """Reads the demand's files against the loaded network (its ``all_edges``); raises :class:`DemandError` with one line."""
    if not demand.routes:
        raise DemandError("no route file given")
    for name, value in (("--begin", demand.begin_s), ("--end", demand.end_s)):
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise DemandError(f"{name} {value:g} is not a time in seconds >= 0")
    if demand.end_s is not None and demand.end_s <= demand.begin_s:
        raise DemandError(f"--begin {demand.begin_s:g} is not before --end {demand.end_s:g}")
    if demand.end_s is not None and demand.end_s - demand.begin_s > MAX_WINDOW_S:
        raise DemandError(f"--begin {demand.begin_s:g} to --end {demand.end_s:g} is over {MAX_WINDOW_S:.0f} s "
                          "(the most steps a run takes)")
    if demand.rv_params not in RV_PARAMS:
        raise DemandError(f"unknown RV parameters {demand.rv_params!r}; choose from {', '.join(RV_PARAMS)}")
    edges = network.all_edges
    unknown: dict[str, None] = {}
    types: dict[str, str] = {}
    counts = {"vehicle": 0, "trip": 0, "flow": 0}
    departs: list[float] = []
    defined: dict[str, dict[str, str]] = {"vehicle": {}, "flow": {}, "vType": {}, "route": {}}  # id -> file, per namespace
    refs: dict[str, dict[str, str]] = {"type": {}, "route": {}}  # referenced id -> the first vehicle naming it
    for f in (*demand.additional, *demand.routes):
        p = Path(f)
        if not p.is_file():
            raise DemandError(f"route file {f} is a folder, not a file" if p.is_dir() else f"route file not found: {f}")
        try:
            with open_xml(p) as fh:
                root_tag, last, open_vehicles = None, None, 0
                for event, el in ET.iterparse(fh, events=("start", "end")):
                    if event == "start":
                        open_vehicles += el.tag in ("vehicle", "trip", "flow")
                        if root_tag is None:
                            root_tag = el.tag
                            if root_tag not in ("routes", "additional"):
                                raise DemandError(f"{p.name}: not a SUMO route file (root element <{root_tag}>, "
                                                  "expected <routes> or <additional>)")  # fmt: skip
                        continue
                    tag = el.tag
                    open_vehicles -= tag in ("vehicle", "trip", "flow")
                    _note_ids(p.name, tag, el, defined, refs, in_vehicle=open_vehicles > 0)
                    if tag == "vType":
                        types[el.get("id")] = el.get("vClass", "")
                    elif tag == "route":
                        for e in (el.get("edges") or "").split():
                            if e not in edges:
                                unknown[e] = None
                    elif tag in counts:
                        counts[tag] += 1
                        for attr in ("from", "to"):
                            e = el.get(attr)
                            if e is not None and e not in edges:
                                unknown[e] = None
                        for e in (el.get("via") or "").split():
                            if e not in edges:
                                unknown[e] = None
                    if tag in counts or tag in ("person", "personFlow", "container"):
                        attr = "begin" if tag.endswith("low") else "depart"
                        d = _depart(el.get(attr), f"{p.name}: <{tag} id=\"{el.get('id')}\"> {attr}")
                        if d is not None:
                            if last is not None and d < last[0]:
                                raise DemandError(f"{p.name}: departures are not sorted ({el.get('id')!r} at {d:g} s after "
                                                  f"{last[1]!r} at {last[0]:g} s); SUMO would skip it: sort the file "
                                                  "by departure time")  # fmt: skip
                            last = (d, el.get("id"))
                            if tag in counts:
                                departs.append(d)
                    if tag in ("vehicle", "trip", "flow", "vType"):
                        el.clear()
        except ET.ParseError as exc:
            raise DemandError(f"{p.name}: not SUMO XML ({exc})") from None
        except (OSError, EOFError, gzip.BadGzipFile) as exc:
            raise DemandError(f"{p.name}: cannot be read ({exc})") from None
    if unknown:
        ids = list(unknown)
        raise DemandError(f"the demand names {len(ids)} edge(s) the network {network.path.name} lacks, e.g. "
                          + ", ".join(ids[:5]))  # fmt: skip
    for kind, namespace in (("type", "vType"), ("route", "route")):
        undefined = [(r, v) for r, v in refs[kind].items() if r not in defined[namespace] and r not in SUMO_TYPES]
        if undefined:
            r, v = undefined[0]
            raise DemandError(f"{v} names {kind}={r!r}, which no file of the demand defines"
                              + (f" ({len(undefined)} undefined {kind}s in all)" if len(undefined) > 1 else ""))
    missing = [t for t in demand.rv_types if t not in types and t != "DEFAULT_VEHTYPE"]
    if missing:
        raise DemandError(f"--rv-types {', '.join(missing)}: not defined in the demand's files "
                          f"(types there: {', '.join(sorted(types)) or 'none, only DEFAULT_VEHTYPE'})")  # fmt: skip
    if not any(counts.values()):
        raise DemandError("the demand holds no <vehicle>, <trip> or <flow>")
    return DemandCheck(counts["vehicle"], counts["trip"], counts["flow"], types,
                       min(departs) if departs else None, max(departs) if departs else None)  # fmt: skip


def read_sumocfg(path: str | Path) -> tuple[Path | None, UserDemand]:
    """A user's ``.sumocfg`` -> (its network file or None, its demand); missing files are a :class:`DemandError`."""
    cfg = Path(path)
    if not cfg.is_file():
        raise DemandError(f"sumocfg not found: {cfg}")
    try:
        root = ET.parse(cfg).getroot()
    except ET.ParseError as exc:
        raise DemandError(f"{cfg.name}: not SUMO XML ({exc})") from None

    def value(name: str) -> str | None:
        el = root.find(f".//{name}")
        return el.get("value") if el is not None else None

    def files(name: str) -> tuple[str, ...]:
        out = []
        for item in (value(name) or "").replace(" ", ",").split(","):
            if item.strip():
                p = (cfg.parent / item.strip()).resolve()
                if not p.is_file():
                    raise DemandError(f"{cfg.name}: {name} {item.strip()} not found (looked in {cfg.parent})")
                out.append(str(p))
        return tuple(out)

    net = files("net-file")
    routes = files("route-files")
    if not routes:
        raise DemandError(f"{cfg.name}: no route-files")
    begin = _time(value("begin"), f"{cfg.name}: <begin value", close="/>") or 0.0
    end_text = value("end")
    if end_text is not None and end_text.strip() in ("-1", "-1.0", "-1.00"):  # SUMO's default: no end
        end_text = None
    end = _time(end_text, f"{cfg.name}: <end value", close="/>")
    return (Path(net[0]) if net else None), UserDemand(routes, files("additional-files"), begin, end)


def demand_sumocfg(net_file: str | Path, demand: UserDemand, out_dir: str | Path, *, name: str = "user") -> Path:
    """Writes ``out_dir/<name>.sumocfg`` that runs ``demand`` on ``net_file``; returns its path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = [f'        <net-file value="{Path(net_file).resolve()}"/>',
            f'        <route-files value="{",".join(demand.routes)}"/>']  # fmt: skip
    if demand.additional:
        rows.append(f'        <additional-files value="{",".join(demand.additional)}"/>')
    time_rows = [f'        <begin value="{demand.begin_s:g}"/>']
    if demand.end_s is not None:
        time_rows.append(f'        <end value="{demand.end_s:g}"/>')
    text = ("<configuration>\n    <input>\n" + "\n".join(rows) + "\n    </input>\n    <time>\n" + "\n".join(time_rows)
            + "\n    </time>\n</configuration>\n")  # fmt: skip
    return write_text_atomic(out / f"{name}.sumocfg", text)


def parse_demand_label(text: str) -> UserDemand | None:
    """``routes:A[,B]`` or ``sumocfg:C`` (a sweep's demand entry) -> UserDemand; a time of day -> None."""
    if text.startswith("routes:"):
        files = tuple(str(Path(p).resolve()) for p in text[len("routes:"):].split(",") if p.strip())
        return UserDemand(files)
    if text.startswith("sumocfg:"):
        return read_sumocfg(text[len("sumocfg:"):])[1]
    return None


LOW_RATE_FIX_BELOW = 0.2  # rates under the low-RV spawns' 0.2 (+ the 0.05 spawn margin, generously) changed


def key_fields(spec) -> dict:
    """A job spec dataclass's fields for its cache key (every job kind uses this one rule).

    ``demand_scale`` only where it is not 1, ``speed_factor_max`` and ``demand`` only where given,
    ``speed_bound`` only where not the default, ``junction_delay`` only where on
    (keys from before they existed stay valid); a user's demand by its files' content, not their paths. Jobs at an
    RV rate below 0.2 carry ``low_rv_spawns_capped``: their generated demand changed when the
    low-RV spawns stopped drawing more RVs than the rest (``build_scenario``).
    """
    d = asdict(spec)
    rates = [d[k] for k in ("target", "rv_rate", "spawn_rv_rate") if isinstance(d.get(k), (int, float))]
    if any(r < LOW_RATE_FIX_BELOW for r in rates):  # generated demand changed there (2026-12-24): new keys
        d["low_rv_spawns_capped"] = True
    if d.get("demand_scale", 1.0) == 1.0:
        d.pop("demand_scale", None)
    if d.get("speed_factor_max", 0) is None:  # SUMO's own speed factors: keys as before the option
        d.pop("speed_factor_max")
    if d.get("speed_bound") == "vehicle":  # the default speed bound: keys as before the option (the controller
        d.pop("speed_bound")  # version, in the key of every job that reads it, names the default of then)
    if d.get("junction_delay") is False:  # an observer only, off: keys as before the option
        d.pop("junction_delay")
    if "demand" in d:
        demand = getattr(spec, "demand", None)
        if demand is None:
            d.pop("demand")
        else:
            d["demand"] = demand.identity()
    return d


def user_run(net_file: str | Path, demand: UserDemand, out_dir: str | Path, *, steps: int, rv_share: float | None,
             seed: int, rvs: bool = True) -> tuple[Path, RvRule]:
    """The ``.sumocfg`` and the RV rule of one run of ``demand`` for ``steps`` seconds from its begin.

    ``rvs=False`` (the no-RV baselines): the same vehicles, none of them an RV.
    """
    end = demand.begin_s + steps + 1
    window = replace(demand, end_s=end if demand.end_s is None else min(end, demand.end_s))
    cfg = demand_sumocfg(net_file, window, out_dir)
    if not rvs:
        return cfg, RvRule(types=frozenset(), share=None, seed=seed, params=demand.rv_params)
    return cfg, RvRule(types=frozenset(demand.rv_types), share=rv_share, seed=seed, params=demand.rv_params)
