"""Typed sweep configs: a TOML file (``tomllib``) plus ``--set KEY=VALUE`` overrides.

A sweep is one ``[sweep]`` table and one table per experiment kind; each kind
is a grid (networks x scenarios x RV targets x methods x seeds) expanded into
jobs by ``experiments.sweep.jobs.expand``. Paths in the file (networks, the
store, a forecaster) are relative to the file's folder; network ``"default"``
is the embedded city.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from experiments.validate import (
    EPSILON, OPEN_RATE, PERIOD_STEPS, RADIUS_M, RATE, RV_RATE, SEED, SPEED_FACTOR_MAX, STEPS, TIMEOUT_S, InvalidValue, Number,
)  # fmt: skip

__all__ = [
    "SweepConfigError", "RouteSelectionGrid", "ForecastDataGrid", "CoordinationGrid", "SweepConfig", "KINDS",
    "load_sweep", "parse_override",
]  # fmt: skip

KINDS = ("route_selection", "forecast_data", "coordination")
DEMAND_PREFIXES = ("routes:", "sumocfg:")  # a user's demand in a scenarios (or demands) list
_OPTIONAL_NUMBERS = {"route_selection.ldp_epsilon", "coordination.speed_factor_max"}  # fields whose default is None but whose values are numbers
NOT_YET: dict[str, str] = {}  # kinds named in the docs that do not exist yet


class SweepConfigError(ValueError):
    """A malformed or inconsistent sweep file (reported as one line)."""


@dataclass(frozen=True)
class RouteSelectionGrid:
    """``[route_selection]``: jobs of ``experiments.route_selection.run_job``.

    Attributes:
      networks: network files or ``"default"``.
      scenarios: times of day (``sumo_shell.scenarios.TIMES_OF_DAY``).
      targets: target RV rates in (0, 1); spawn rate = target + 0.05.
      methods: of ``experiments.route_selection.METHODS``.
      seeds: demand and SUMO seeds.
      steps: simulated seconds per job.
      period_steps: coordinator round every K steps.
      forecaster: fitted propagation parameters (.npz) for paper/ours, or None.
      ldp_epsilon: epsilon-LDP rate reports for paper/ours, or None.
    """

    networks: tuple[str, ...] = ("default",)
    scenarios: tuple[str, ...] = ("evening",)
    targets: tuple[float, ...] = (0.5,)
    methods: tuple[str, ...] = ("baseline", "paper", "ours", "floor")
    seeds: tuple[int, ...] = (0,)
    steps: int = 900
    period_steps: int = 10
    forecaster: str | None = None
    ldp_epsilon: float | None = None

    def validate(self) -> None:
        from experiments.route_selection import METHODS

        _check_scenarios(self.scenarios, "route_selection")
        _check_members(self.methods, METHODS, "route_selection.methods")
        _check_numbers(self.targets, OPEN_RATE, "route_selection.targets")
        _check_common(self, "route_selection")
        _check_number(self.period_steps, PERIOD_STEPS, "route_selection.period_steps")
        if self.ldp_epsilon is not None:
            _check_number(self.ldp_epsilon, EPSILON, "route_selection.ldp_epsilon")
        if self.forecaster is not None and not Path(self.forecaster).exists():
            raise SweepConfigError(f"route_selection.forecaster not found: {self.forecaster}")


@dataclass(frozen=True)
class ForecastDataGrid:
    """``[forecast_data]``: runs of ``sumo_shell.collect.collect_run`` (arrays stored as .npz).

    Attributes:
      networks: network files or ``"default"``.
      scenarios: times of day.
      spawn_rv_rates: RV probabilities at spawn (this kind's RV-target axis).
      seeds: demand and SUMO seeds.
      steps: simulated seconds per run.
      radius_m: sensing radius, m.
    """

    networks: tuple[str, ...] = ("default",)
    scenarios: tuple[str, ...] = ("evening",)
    spawn_rv_rates: tuple[float, ...] = (0.55,)
    seeds: tuple[int, ...] = (0,)
    steps: int = 2000
    radius_m: float = 30.0

    def validate(self) -> None:
        _check_scenarios(self.scenarios, "forecast_data")
        _check_numbers(self.spawn_rv_rates, RATE, "forecast_data.spawn_rv_rates")
        _check_number(self.radius_m, RADIUS_M, "forecast_data.radius_m")
        _check_common(self, "forecast_data")


@dataclass(frozen=True)
class CoordinationGrid:
    """``[coordination]``: jobs of ``experiments.coordination.run_job`` (NoTL / TL / Wang / ours).

    Attributes:
      networks: network files, ``"default"`` or ``"sumo:<path inside SUMO_HOME>"``.
      scenarios: times of day.
      rates: RV rates of the RL methods (wang, ours); notl and tl run once per scenario and seed.
      methods: of ``experiments.coordination.METHODS``.
      seeds: demand and SUMO seeds.
      steps: simulated seconds per job.
      checkpoint: Stop/Go checkpoint stem; empty: the shipped Colorado Springs one.
      policy: the ``learned`` method's v2 checkpoint stem; empty: the shipped one.
      forecaster: propagation parameters (.npz) for ours' coordinator, or None.
      physics: junction physics (``sumo_shell.physics.PHYSICS``), recorded in every job.
      speed_factor_max: generated demand: every driver's speed factor cut here (in [1, 2]), or
        None for SUMO's distribution (``sumo_shell.scenarios.VehicleTypes``).
      speed_bound: the reservation's top speed of each driver (``sumo_shell.physics.SPEED_BOUNDS``):
        ``vehicle`` (its own) or ``cap`` (1.25x the limit for all).
      junction_delay: also measure every candidate junction's delay (``--junction-delay``).
    """

    networks: tuple[str, ...] = ("default",)
    scenarios: tuple[str, ...] = ("evening",)
    rates: tuple[float, ...] = (0.5, 0.6, 0.8)
    methods: tuple[str, ...] = ("notl", "tl", "wang", "ours")
    seeds: tuple[int, ...] = (0,)
    steps: int = 1000
    checkpoint: str = ""
    forecaster: str | None = None
    physics: str = "priority"
    policy: str = ""
    speed_factor_max: float | None = None
    speed_bound: str = "vehicle"
    junction_delay: bool = False

    def validate(self) -> None:
        from experiments.coordination import METHODS
        from sumo_shell.physics import PHYSICS, SPEED_BOUNDS

        if self.physics not in PHYSICS:
            raise SweepConfigError(f"coordination.physics must be one of {', '.join(PHYSICS)}, got {self.physics!r}")
        if self.speed_bound not in SPEED_BOUNDS:
            raise SweepConfigError(f"coordination.speed_bound must be one of {', '.join(SPEED_BOUNDS)}, "
                                   f"got {self.speed_bound!r}")
        from experiments.coordination import HYBRID_METHODS
        from experiments.hybrid import CALIBRATION_SEED

        if any(m in HYBRID_METHODS for m in self.methods) and CALIBRATION_SEED in self.seeds:
            raise SweepConfigError(f"coordination.seeds must not hold {CALIBRATION_SEED}, the hybrid calibration seed")

        _check_scenarios(self.scenarios, "coordination")
        _check_members(self.methods, METHODS, "coordination.methods")
        _check_numbers(self.rates, RV_RATE, "coordination.rates")
        if self.speed_factor_max is not None:
            _check_number(self.speed_factor_max, SPEED_FACTOR_MAX, "coordination.speed_factor_max")
            users = [s for s in self.scenarios if str(s).startswith(("routes:", "sumocfg:"))]
            if users:
                raise SweepConfigError(f"coordination.speed_factor_max cuts generated demand only; {users[0]!r} keeps "
                                       "its own vTypes' speed factors")  # fmt: skip
        _check_common(self, "coordination")
        if self.forecaster is not None and not Path(self.forecaster).exists():
            raise SweepConfigError(f"coordination.forecaster not found: {self.forecaster}")
        from mtjax.intersection import checkpoint as ckpt

        from experiments.coordination import LEARNED_METHODS, STOPGO_METHODS, checkpoint_physics

        if any(m in LEARNED_METHODS for m in self.methods):
            try:
                pol = ckpt.load(self.policy_path)
            except ckpt.CheckpointError as exc:
                raise SweepConfigError(f"coordination.policy: {exc}") from None
            if pol.observation != "v2" or checkpoint_physics(pol) != self.physics:
                raise SweepConfigError(f"coordination.policy: not a v2 checkpoint trained under physics {self.physics}")
        if not any(m in STOPGO_METHODS for m in self.methods):
            return
        try:
            cp = ckpt.load(self.checkpoint_path)
        except ckpt.CheckpointError as exc:
            raise SweepConfigError(f"coordination.checkpoint: {exc}") from None
        if cp.observation != "paper":
            raise SweepConfigError(f"coordination.checkpoint: a {cp.observation} policy checkpoint; the Stop/Go "
                                   "methods (wang, ours) take the paper's observation (`mtjax train intersection`); "
                                   "a v2 policy goes in coordination.policy with the learned method")  # fmt: skip
        if checkpoint_physics(cp) != self.physics:
            raise SweepConfigError(
                f"coordination.checkpoint was trained under physics {checkpoint_physics(cp)}, not {self.physics}"
            )

    @property
    def checkpoint_path(self) -> str:
        from experiments.coordination import DEFAULT_CHECKPOINT

        return self.checkpoint or str(DEFAULT_CHECKPOINT)

    @property
    def policy_path(self) -> str:
        from experiments.coordination import DEFAULT_POLICY

        return self.policy or str(DEFAULT_POLICY)


@dataclass(frozen=True)
class SweepConfig:
    """One sweep.

    Attributes:
      name: a label for progress lines.
      store: the SQLite results store (artefacts go to ``<store>.files/``).
      sumo_outputs: also write SUMO's tripinfo and edgeData per simulation job.
      timeout_s: a job running longer is stopped and recorded as failed; None: no limit.
      route_selection, forecast_data, coordination: the grids; None when the file has no such table.
    """

    name: str
    store: Path
    sumo_outputs: bool = False
    timeout_s: float | None = None
    route_selection: RouteSelectionGrid | None = None
    forecast_data: ForecastDataGrid | None = None
    coordination: CoordinationGrid | None = None

    def grids(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in KINDS if getattr(self, k) is not None}


def _check_scenarios(names: tuple[str, ...], where: str) -> None:
    """Times of day, or a user's demand: ``routes:FILE[,FILE]`` / ``sumocfg:FILE`` (files must exist)."""
    from sumo_shell.scenarios import TIMES_OF_DAY

    generated = tuple(n for n in names if not n.startswith(DEMAND_PREFIXES))
    if not names:
        raise SweepConfigError(f"{where}.scenarios is empty")
    if generated:
        _check_members(generated, tuple(TIMES_OF_DAY), f"{where}.scenarios")
    for n in names:
        if n.startswith(DEMAND_PREFIXES):
            files = [f for f in n.split(":", 1)[1].split(",") if f.strip()]
            missing = [f for f in files if not Path(f).is_file()]
            if not files or missing:
                raise SweepConfigError(f"{where}.scenarios: {n!r}: file not found: {(missing or ['(none given)'])[0]}")


def _check_members(values: tuple, allowed: tuple, where: str) -> None:
    if not values:
        raise SweepConfigError(f"{where} is empty")
    for v in values:
        if v not in allowed:
            raise SweepConfigError(f"{where}: unknown {v!r}; choose from {', '.join(allowed)}")


def _check_number(value, rule: Number, where: str):
    """The CLI's validator (``experiments.validate``) on a sweep value: the same rule, the same words."""
    try:
        return rule.check(value)
    except InvalidValue as exc:
        raise SweepConfigError(f"{where} {exc}") from None


def _check_numbers(values: tuple, rule: Number, where: str) -> None:
    if not values:
        raise SweepConfigError(f"{where} is empty")
    for v in values:
        _check_number(v, rule, where)


def _check_common(grid, where: str) -> None:
    if not grid.networks or any(not str(n).strip() for n in grid.networks):
        raise SweepConfigError(f"{where}.networks is empty or names an empty path")
    if not grid.seeds:
        raise SweepConfigError(f"{where}.seeds must be a non-empty list of integers >= 0 (or a count)")
    _check_numbers(grid.seeds, SEED, f"{where}.seeds")
    _check_number(grid.steps, STEPS, f"{where}.steps")


def _coerce(value: Any, default: Any, key: str) -> Any:
    """Converts a TOML value to the type of the field's default (tuples from lists, ints to floats)."""
    if isinstance(default, tuple):
        if key.endswith(".seeds") and isinstance(value, int) and not isinstance(value, bool):
            value = list(range(value))  # seeds = 3 means seeds 0, 1, 2
        if not isinstance(value, list):
            value = [value]
        kind = type(default[0])
        return tuple(_coerce(v, kind(), key) for v in value)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise SweepConfigError(f"{key} must be true or false, got {value!r}")
        return value
    if isinstance(default, float) or key in _OPTIONAL_NUMBERS:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SweepConfigError(f"{key} must be a number, got {value!r}")
        return float(value)
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise SweepConfigError(f"{key} must be an integer, got {value!r}")
        return value
    if not isinstance(value, str):
        raise SweepConfigError(f"{key} must be a string, got {value!r}")
    return value


def _resolve_demand(entry: str, base: Path) -> str:
    if not entry.startswith(DEMAND_PREFIXES):
        return entry
    kind, files = entry.split(":", 1)
    return kind + ":" + ",".join(str((base / f.strip()).resolve()) for f in files.split(",") if f.strip())


def _grid(cls, table: dict, section: str, base: Path):
    if not isinstance(table, dict):
        raise SweepConfigError(f"[{section}] must be a table of keys (`[{section}]` then `key = value` lines), "
                               f"got {type(table).__name__} {table!r:.40}")  # fmt: skip
    table = dict(table)
    if "demands" in table:  # the same list under the name that says what it may hold
        if "scenarios" in table:
            raise SweepConfigError(f"[{section}]: give scenarios or demands, not both")
        table["scenarios"] = table.pop("demands")
    names = {f.name: f for f in fields(cls)}
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise SweepConfigError(f"[{section}]: unknown key(s) {', '.join(unknown)}; known: {', '.join(names)}")
    proto = cls()
    kw = {k: _coerce(v, getattr(proto, k), f"{section}.{k}") for k, v in table.items()}
    if "scenarios" in kw:  # a user's demand files are relative to the sweep file, like networks
        kw["scenarios"] = tuple(_resolve_demand(s, base) for s in kw["scenarios"])
    if "networks" in kw:
        kw["networks"] = tuple(
            n if n == "default" or n.startswith("sumo:") else str((base / n).resolve()) for n in kw["networks"]
        )
    if kw.get("forecaster"):
        kw["forecaster"] = str((base / kw["forecaster"]).resolve())
    if kw.get("checkpoint"):
        kw["checkpoint"] = str((base / kw["checkpoint"]).resolve())
    if kw.get("policy"):
        kw["policy"] = str((base / kw["policy"]).resolve())
    grid = replace(proto, **kw)
    grid.validate()
    return grid


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"route_selection.steps=60"`` -> (``["route_selection", "steps"]``, 60); the value is read as TOML, else a string."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise SweepConfigError(f"--set wants KEY=VALUE (e.g. route_selection.steps=60), got {text!r}")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return [p.strip() for p in key.split(".")], value


def load_sweep(path: str | Path, overrides: tuple[str, ...] | list[str] = (), *, store: str | Path | None = None) -> SweepConfig:
    """Reads a sweep TOML file, applies ``--set`` overrides, validates.

    Raises:
      SweepConfigError: unreadable TOML, unknown tables or keys, bad values,
        a kind that does not exist yet.
      FileNotFoundError: no such file.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"sweep file not found: {path}")
    if not path.is_file():
        raise SweepConfigError(f"{path} is not a file: give a sweep TOML file (`mtjax sweep example` writes one)")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise SweepConfigError(f"{path}: not valid TOML: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SweepConfigError(f"{path}: cannot read it as a TOML text file ({exc})") from None
    for text in overrides:
        keys, value = parse_override(text)
        node = data
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise SweepConfigError(f"--set {text!r}: {k!r} is not a table")
        node[keys[-1]] = value
    for kind, why in NOT_YET.items():
        if kind in data:
            raise SweepConfigError(f"[{kind}]: {why}; supported kinds: {', '.join(KINDS)}")
    unknown = sorted(set(data) - {"sweep", *KINDS})
    if unknown:
        raise SweepConfigError(f"unknown table(s) {', '.join(unknown)}; known: sweep, {', '.join(KINDS)}")
    if not isinstance(data.get("sweep", {}), dict):
        raise SweepConfigError(f"[sweep] must be a table of keys (name, store, ...), got {data['sweep']!r:.40}")
    head = dict(data.get("sweep", {}))
    extra = sorted(set(head) - {"name", "store", "sumo_outputs", "timeout_s"})
    if extra:
        raise SweepConfigError(f"[sweep]: unknown key(s) {', '.join(extra)}; known: name, store, sumo_outputs, timeout_s")
    timeout = head.get("timeout_s")
    if timeout is not None:
        timeout = float(_check_number(timeout, TIMEOUT_S, "sweep.timeout_s"))
    base = path.resolve().parent
    grids = {
        "route_selection": _grid(RouteSelectionGrid, data["route_selection"], "route_selection", base)
        if "route_selection" in data else None,
        "forecast_data": _grid(ForecastDataGrid, data["forecast_data"], "forecast_data", base) if "forecast_data" in data else None,
        "coordination": _grid(CoordinationGrid, data["coordination"], "coordination", base) if "coordination" in data else None,
    }  # fmt: skip
    if not any(grids.values()):
        raise SweepConfigError(f"{path}: no experiment table; add one of {', '.join(f'[{k}]' for k in KINDS)}")
    store_name = str(_coerce(head.get("store", path.stem + ".sqlite"), "", "sweep.store"))
    if not store_name.strip():
        raise SweepConfigError("sweep.store must name a file")
    store_path = Path(store) if store is not None else base / store_name
    return SweepConfig(
        name=_coerce(head.get("name", path.stem), "", "sweep.name"),
        store=store_path.resolve(),
        sumo_outputs=_coerce(head.get("sumo_outputs", False), False, "sweep.sumo_outputs"),
        timeout_s=timeout,
        **grids,
    )
