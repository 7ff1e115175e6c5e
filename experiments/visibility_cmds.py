"""``mtjax data visibility``: how much of the true RV shortage a dataset's crowdsensed estimate sees.

Reads a ``mtjax data collect`` dataset (ground truth and the paper's crowdsensed ``P_e``, ``N_e``
per segment and step) and, per run and pooled, splits the true deficit ``max(0, P_target N - R)``
by what the coordinator could act on (``mtjax.shortage.deficit_visibility``): the share on cells
where a whole RV is missing, the share on segments no RV reports from, and how often a true
whole-RV deficit also shows in the estimate. Writes nothing.
"""

from __future__ import annotations

import argparse
import json

import jax
import numpy as np

from experiments.common import CliError
from experiments.validate import OPEN_RATE, nonempty_text, number_list
from mtjax.forecast.dataset import DatasetError, ForecastDataset, load_dataset
from mtjax.shortage import DeficitVisibility, deficit_visibility, visibility_shares

__all__ = ["add_arguments", "main", "visibility_rows"]

_PER_RUN = jax.jit(jax.vmap(deficit_visibility, in_axes=(0, 0, 0, 0, 0, 0, None)))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=nonempty_text, required=True, help="dataset folder (from `mtjax data collect`)")
    p.add_argument("--target", type=number_list(OPEN_RATE), default=[0.5],
                   help="comma list of target RV rates in (0, 1) (default 0.5)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="end with one JSON line (every row's sums and shares)")


def _row(sums: dict[str, float]) -> dict[str, float | None]:
    return {**sums, **visibility_shares(sums)}


def visibility_rows(ds: ForecastDataset, target: float) -> list[dict]:
    """One row per run, then the pooled row (``run`` = ``"all"``): the sums and the shares (None: nothing to divide)."""
    sums = _PER_RUN(ds.true_count, ds.true_rv_rate, ds.true_mask, ds.est_count, ds.est_rv_rate, ds.est_mask,
                    np.float32(target))  # fmt: skip
    per_run = np.stack([np.asarray(f, np.float64) for f in sums], axis=1)  # (R, fields)
    names = DeficitVisibility._fields
    rows = [{"run": r, "seed": ds.seeds[r] if r < len(ds.seeds) else None, "target": target,
             **_row(dict(zip(names, map(float, per_run[r]))))} for r in range(ds.n_runs)]  # fmt: skip
    rows.append({"run": "all", "seed": None, "target": target, **_row(dict(zip(names, map(float, per_run.sum(0)))))})
    return rows


def _pct(x: float | None) -> str:
    return "    -" if x is None else f"{100 * x:5.1f}"


def main(args: argparse.Namespace) -> int:
    try:
        ds = load_dataset(args.data)
    except DatasetError as exc:
        raise CliError(str(exc)) from None
    print(f"{args.data}: {ds.n_runs} run(s) x {ds.n_steps} steps x {ds.n_segments} segments; "
          "shares of the true deficit max(0, P_target N - R), in %")  # fmt: skip
    print(f"{'target':>6} {'run':>4} {'seed':>6} {'index':>7} {'whole':>6} {'unobs':>6} {'no RV':>6} "
          f"{'whole obs':>9} {'whole seen':>10}")
    out = []
    for target in args.target:
        rows = visibility_rows(ds, float(target))
        out += rows
        for r in rows:
            seed = "" if r["seed"] is None else r["seed"]
            index = "      -" if r["index"] is None else f"{r['index']:7.4f}"
            print(f"{target:>6g} {r['run']:>4} {seed:>6} {index} {_pct(r['whole_share']):>6} "
                  f"{_pct(r['unobserved_share']):>6} {_pct(r['no_rv_share']):>6} {_pct(r['whole_observed_share']):>9} "
                  f"{_pct(r['whole_seen_share']):>10}")  # fmt: skip
    print("index: vehicle-weighted shortage index; whole: on cells missing at least one whole RV; unobs: on cells the "
          "estimate does not observe; no RV: on cells holding no RV; whole obs / whole seen: of the cells missing a "
          "whole RV, those the estimate observes / where it too shows a whole RV missing")  # fmt: skip
    if args.json:  # strict JSON: a share with nothing to divide is null
        print(json.dumps({"data": args.data, "rows": out}, allow_nan=False))
    return 0
