"""SUMO's own tripinfo and edgeData reproduce mtjax's waiting time and per-segment RV rates."""

from __future__ import annotations

import numpy as np
import pytest

from experiments.cli import main
from experiments.common import resolve_network
from experiments.sweep.store import SweepStore, files_dir
from sumo_shell.outputs import read_edge_seconds, read_tripinfo

SWEEP = """
[sweep]
name = "outputs"
store = "o.sqlite"

[route_selection]
scenarios = ["evening"]
targets = [0.5]
methods = ["baseline"]
seeds = [0]
steps = 120
"""


@pytest.mark.slow
def test_sumo_outputs__recompute_waiting_and_rv_rates(tmp_path):
    toml = tmp_path / "o.toml"
    toml.write_text(SWEEP)
    assert main(["sweep", "run", str(toml), "--workers", "1", "--sumo-outputs"]) == 0
    with SweepStore(tmp_path / "o.sqlite") as store:
        (row,) = store.rows()
    assert row.config["sumo_outputs"] and {"tripinfo.xml", "edgedata_all.xml", "edgedata_rv.xml"} <= set(row.files)
    folder = files_dir(tmp_path / "o.sqlite") / row.key
    res = row.result

    # waiting: mean over every vehicle that entered (unfinished included) of seconds below 0.1 m/s
    trips = [t for t in read_tripinfo(folder / "tripinfo.xml") if t["depart"] >= 0]  # departed ones only
    assert len(trips) == res["metrics"]["vehicles"]
    assert any(t["arrival"] < 0 for t in trips)  # unfinished trips are in the file
    sumo_wait = sum(t["waitingTime"] for t in trips) / len(trips)
    assert abs(sumo_wait - res["metrics"]["avg_waiting_s"]) <= 0.01  # mtjax rounds to 1e-4 s

    # RV rates: per segment RV-seconds / vehicle-seconds vs mtjax's RV-steps / vehicle-steps
    net = resolve_network("default")
    every = read_edge_seconds(folder / "edgedata_all.xml", net.index, net.n_segments)
    rv = read_edge_seconds(folder / "edgedata_rv.xml", net.index, net.n_segments)
    mine = np.array([np.nan if v is None else v for v in res["per_segment_rv_rate"]])
    held_sumo, held_mine = every > 0, np.isfinite(mine)
    both = held_sumo & held_mine
    assert both.sum() >= 0.95 * max(held_sumo.sum(), held_mine.sum())
    sumo_rate = rv[both] / every[both]
    diff = np.abs(sumo_rate - mine[both])
    # sampledSeconds count fractions of a step where a vehicle enters or leaves; mtjax counts whole steps
    assert (diff * every[both]).sum() / every[both].sum() <= 0.01
    assert diff[every[both] >= 10].max() <= 0.1
    sumo_cum = np.maximum(0.0, 0.5 - rv[held_sumo] / every[held_sumo]).mean()
    assert abs(sumo_cum - res["shortage"]["cumulative"]) <= 0.005
