"""Side-by-side timings of the mtjax kernels against networkx, scipy, numpy and statsmodels.

Run ``python -m benchmarks.kernels --json`` (``--quick`` for a smoke run,
``--data FILE.npz`` for the forecasting data of ``mtjax data collect``).
Ratios are speed-ups: ``reference_time / mtjax_time`` (below 1 = mtjax slower).
Times are medians after compilation; compile times are reported separately.
The last stdout line is one JSON object.
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import networkx as nx
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra

from mtjax import RoadGraph, predecessor_table, propagation, routing, sensing

REPO = Path(__file__).resolve().parents[1]
COLORADO_NET = REPO.parent / "shared" / "data" / "colorado_springs" / "colorado_springs.net.xml.gz"
COLORADO_ROUTES = COLORADO_NET.parent / "colorado_springs_1000s.rou.xml.gz"


def median_time(fn, repeats: int) -> float:
    """Median wall time of ``fn()`` in seconds (``fn`` must block until done)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def compile_and_run(fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def log(msg: str) -> None:
    print(msg, flush=True)


# ----------------------------------------------------------------------------- routing


def _mm_lengths(graph: RoadGraph) -> np.ndarray:
    return np.round(np.asarray(graph.length, np.float64) * 1000.0) / 1000.0


def _csr(graph: RoadGraph) -> sp.csr_matrix:
    s, r = np.asarray(graph.senders), np.asarray(graph.receivers)
    n = graph.n_segments
    return sp.csr_matrix((_mm_lengths(graph)[r], (s, r)), shape=(n, n))


def _pairs(graph: RoadGraph, n_pairs: int, n_shortage: int, seed: int):
    """RV-task pairs inside the largest strongly connected component (all scores finite)."""
    rng = np.random.default_rng(seed)
    _, label = connected_components(_csr(graph), directed=True, connection="strong")
    big = np.flatnonzero(label == np.bincount(label).argmax())
    pool = rng.choice(big, min(n_shortage, big.size), replace=False)
    cur = rng.choice(big, n_pairs).astype(np.int32)
    sh = rng.choice(pool, n_pairs).astype(np.int32)
    dst = rng.choice(big, n_pairs).astype(np.int32)
    return cur, sh, dst


def _scores_from(d_cs, d_sd, cur, sh, length, curr):
    dis = np.where(cur == sh, 0.0, d_cs - length[sh])
    return dis + (d_cs + d_sd) - curr


def scipy_scores(csr, csr_t, length, cur, sh, dst, curr):
    """The same scores with scipy: Dijkstra from and (on the transpose) to each distinct shortage segment."""
    uniq, row = np.unique(sh, return_inverse=True)
    fwd = dijkstra(csr, indices=uniq)
    rev = dijkstra(csr_t, indices=uniq)
    return _scores_from(rev[row, cur], fwd[row, dst], cur, sh, length, curr)


def networkx_scores(g, length, cur, sh, dst, curr):
    out = np.empty(cur.size)
    for i, (c, s, d) in enumerate(zip(cur.tolist(), sh.tolist(), dst.tolist())):
        d_cs = nx.dijkstra_path_length(g, c, s)
        d_sd = nx.dijkstra_path_length(g, s, d)
        out[i] = (0.0 if c == s else d_cs - length[s]) + d_cs + d_sd - curr[i]
    return out


def bench_routing(graph: RoadGraph, n_pairs: int, repeats: int, *, with_networkx: bool, with_table: bool, n_shortage: int):
    csr = _csr(graph)
    csr_t = csr.T.tocsr()
    length = _mm_lengths(graph)
    cur, sh, dst = _pairs(graph, n_pairs, n_shortage, seed=0)
    curr = dijkstra(csr, indices=np.unique(cur))  # the RVs' current route: a shortest one (untimed setup)
    curr = curr[np.searchsorted(np.unique(cur), cur), dst]
    curr32 = curr.astype(np.float32)
    curr = curr32.astype(np.float64)  # every implementation sees the same Len(curr_route)
    width = max(routing.max_degree(graph), routing.max_degree(graph, reverse=True))
    res = {"n_segments": graph.n_segments, "n_pairs": n_pairs, "distinct_shortage": int(np.unique(sh).size)}
    args = (graph, jnp.asarray(cur), jnp.asarray(sh), jnp.asarray(dst), jnp.asarray(curr32))

    sparse_fn = jax.jit(functools.partial(routing.score_tasks, width=width, max_sources=n_shortage))
    got_sparse, res["jax_sparse_compile_s"] = compile_and_run(sparse_fn, *args)
    res["jax_sparse_ms"] = 1e3 * median_time(lambda: jax.block_until_ready(sparse_fn(*args)), repeats)

    t_scipy = median_time(lambda: scipy_scores(csr, csr_t, length, cur, sh, dst, curr), repeats)
    ref = scipy_scores(csr, csr_t, length, cur, sh, dst, curr)
    res["scipy_ms"] = 1e3 * t_scipy
    res["jax_sparse_vs_scipy_max_abs_m"] = float(np.max(np.abs(np.asarray(got_sparse) - ref)))
    t_jax = res["jax_sparse_ms"] / 1e3

    if with_table:
        table_fn = jax.jit(functools.partial(routing.distance_table, width=width))
        table, res["table_build_s"] = compile_and_run(table_fn, graph)  # once per network (compile + all pairs)
        table_score = jax.jit(lambda g, c, s, d, l, t: routing.score_tasks_mm(g, c, s, d, l, table=t))
        got_mm, res["jax_table_compile_s"] = compile_and_run(table_score, *args, table)
        res["jax_table_ms"] = 1e3 * median_time(lambda: jax.block_until_ready(table_score(*args, table)), repeats)
        got_table = np.where(np.asarray(got_mm) >= routing.UNREACHABLE_MM, np.inf, np.asarray(got_mm) / 1000.0)
        res["jax_table_vs_scipy_max_abs_m"] = float(np.max(np.abs(got_table - ref)))
        f32 = jax.jit(lambda g, c, s, d, l, t: routing.score_tasks(g, c, s, d, l, table=t))(*args, table)
        res["float32_output_vs_scipy_max_abs_m"] = float(np.max(np.abs(np.asarray(f32, np.float64) - ref)))
        t_jax = res["jax_table_ms"] / 1e3
    res["vs_scipy"] = t_scipy / t_jax

    if with_networkx:
        g = nx.DiGraph()
        g.add_nodes_from(range(graph.n_segments))
        s, r = np.asarray(graph.senders), np.asarray(graph.receivers)
        g.add_weighted_edges_from((int(a), int(b), float(length[b])) for a, b in zip(s, r))
        t0 = time.perf_counter()
        nx_scores = networkx_scores(g, length, cur, sh, dst, curr)
        t_nx = time.perf_counter() - t0  # one pass: it takes seconds
        res["networkx_ms"] = 1e3 * t_nx
        best = got_table if with_table else got_sparse
        res["jax_vs_networkx_max_abs_m"] = float(np.max(np.abs(np.asarray(best, np.float64) - nx_scores)))
        res["vs_networkx"] = t_nx / t_jax
    return res


# ----------------------------------------------------------------------------- rollout


def _stable_params(graph: RoadGraph, seed: int = 0) -> propagation.PropagationParams:
    rng = np.random.default_rng(seed)
    n = graph.n_segments
    pred, pm = predecessor_table(graph)
    weight = np.where(pm, rng.uniform(0.0, 0.5, pm.shape), 0.0) / np.maximum(pm.sum(1, keepdims=True), 1)
    return propagation.PropagationParams(
        neighbours=jnp.asarray(np.where(pm, pred, np.arange(n)[:, None]), jnp.int32),
        weight=jnp.asarray(weight[:, :, None], jnp.float32),
        self_weight=jnp.asarray(rng.uniform(0.3, 0.5, (n, 1)), jnp.float32),
        intercept=jnp.asarray(rng.uniform(0.0, 0.1, (n, 1)), jnp.float32),
        n_obs=jnp.ones((n,), jnp.int32),
    )


def bench_rollout(graph: RoadGraph, params: propagation.PropagationParams, horizon: int, repeats: int):
    n = graph.n_segments
    s, r = np.asarray(graph.senders), np.asarray(graph.receivers)
    alpha = np.asarray(propagation.arc_weights(params, graph)[:, 0], np.float32)
    sw = np.asarray(params.self_weight[:, 0], np.float32)
    c = np.asarray(params.intercept[:, 0], np.float32)
    csr = (sp.csr_matrix((alpha, (r, s)), shape=(n, n)) + sp.diags(sw)).tocsr().astype(np.float32)
    res = {}
    rng = np.random.default_rng(0)
    for b in (1, 64):
        x0 = rng.uniform(0, 1, (b, n)).astype(np.float32)

        def numpy_loop():
            x, out = x0.T.copy(), np.empty((horizon, n, b), np.float32)
            for t in range(horizon):
                flow = np.zeros((n, b), np.float32)
                np.add.at(flow, r, alpha[:, None] * x[s])
                x = sw[:, None] * x + flow + c[:, None]
                out[t] = x
            return out

        def scipy_loop():
            x, out = x0.T.copy(), np.empty((horizon, n, b), np.float32)
            for t in range(horizon):
                x = csr @ x + c[:, None]
                out[t] = x
            return out

        if b == 1:
            fn = jax.jit(functools.partial(propagation.rollout, horizon=horizon))
            arg = jnp.asarray(x0[0])
        else:
            fn = jax.jit(functools.partial(propagation.rollout_many, horizon=horizon))
            arg = jnp.asarray(x0.T)  # (n, B): batch on the trailing axis
            vm = jax.jit(jax.vmap(functools.partial(propagation.rollout, horizon=horizon), in_axes=(None, None, 0)))
            varg = jnp.asarray(x0)
            _, res["rollout64_vmap_compile_s"] = compile_and_run(vm, params, graph, varg)
            res["jax_vmap64_ms"] = 1e3 * median_time(lambda: jax.block_until_ready(vm(params, graph, varg)), repeats)
        out, res[f"rollout{b}_compile_s"] = compile_and_run(fn, params, graph, arg)
        res[f"jax{b}_ms"] = 1e3 * median_time(lambda: jax.block_until_ready(fn(params, graph, arg)), repeats)
        res[f"numpy{b}_ms"] = 1e3 * median_time(numpy_loop, repeats)
        res[f"scipy{b}_ms"] = 1e3 * median_time(scipy_loop, repeats)
        ref = scipy_loop()
        mine = np.asarray(out)
        mine = mine[:, :, None] if b == 1 else mine
        res[f"rollout{b}_max_abs_diff"] = float(np.max(np.abs(mine - ref)))
        res[f"rollout{b}_vs_scipy"] = res[f"scipy{b}_ms"] / res[f"jax{b}_ms"]
        res[f"rollout{b}_vs_numpy"] = res[f"numpy{b}_ms"] / res[f"jax{b}_ms"]
    return res


# ----------------------------------------------------------------------------- fit


def load_forecast_data(data: str | None, quick: bool, graph: RoadGraph):
    """``(rv_rate, mask, source)``: the --data file, else a small real SUMO collection, else None."""
    if data and Path(data).exists():
        with np.load(data) as f:
            rate = f["rv_rate"] if "rv_rate" in f else f["est_rv_rate"]
            mask = f["mask"] if "mask" in f else f["est_mask"]
            return np.asarray(rate, np.float32), np.asarray(mask, bool), f"file {data}"
    try:
        from sumo_shell.collect import collect_rv_rate
    except ImportError:
        return None, None, "sumo_shell.collect.collect_rv_rate not available"
    runs, steps = (2, 300) if quick else (4, 1000)
    log(f"[fit] no --data file: collecting {runs} x {steps} steps of real SUMO data (Colorado Springs)")
    rates, masks = [], []
    for seed in range(runs):
        rate, mask = collect_rv_rate(COLORADO_NET, COLORADO_ROUTES, steps, seed)
        rates.append(rate)
        masks.append(mask)
    rate, mask = np.stack(rates).astype(np.float32), np.stack(masks).astype(bool)
    if rate.shape[-1] != graph.n_segments:
        return None, None, f"collected data has {rate.shape[-1]} segments, graph {graph.n_segments}"
    return rate, mask, f"sumo_shell.collect.collect_rv_rate {runs} runs x {steps} steps"


def bench_fit(graph: RoadGraph, rate: np.ndarray, mask: np.ndarray, repeats: int):
    from statsmodels.tsa.api import VAR

    rate = np.where(mask, np.nan_to_num(rate), 0.0).astype(np.float32)
    runs, t, n = rate.shape
    split = int(0.7 * t)
    train, test = rate[:, :split], rate[:, split:]
    mtrain, mtest = mask[:, :split], mask[:, split:]
    width = routing.max_degree(graph)
    fit_fn = jax.jit(functools.partial(propagation.fit, width=width))
    params, compile_s = compile_and_run(fit_fn, graph, jnp.asarray(train), jnp.asarray(mtrain))
    fit_s = median_time(lambda: jax.block_until_ready(fit_fn(graph, jnp.asarray(train), jnp.asarray(mtrain))), repeats)

    # statsmodels VAR(1) with a constant on the same training windows, runs concatenated.
    endog = train.reshape(-1, n).astype(np.float64)
    keep = endog.std(axis=0) > 0  # VAR rejects constant columns
    t0 = time.perf_counter()
    var = VAR(endog[:, keep]).fit(1, trend="c")
    var_s = time.perf_counter() - t0

    step = jax.jit(jax.vmap(propagation.predict, in_axes=(None, None, 0)))
    xin, yout = test[:, :-1].reshape(-1, n), test[:, 1:].reshape(-1, n)
    ok = (mtest[:, :-1] & mtest[:, 1:]).reshape(-1, n)
    ours = np.asarray(step(params, graph, jnp.asarray(xin)))
    coefs, const = var.coefs[0], var.intercept
    var_pred = np.zeros_like(yout)
    var_pred[:, keep] = xin[:, keep].astype(np.float64) @ coefs.T + const
    var_pred[:, ~keep] = endog[0, ~keep]
    mae_ours = float(np.abs(ours - yout)[ok].mean())
    mae_var = float(np.abs(var_pred - yout)[ok].mean())
    return {
        "fit_rows": int(runs * (split - 1)),
        "fit_s": fit_s,
        "fit_compile_s": compile_s,
        "var_fit_s": var_s,
        "test_mae_1step_ours": mae_ours,
        "test_mae_1step_var": mae_var,
        "fit_vs_var": var_s / fit_s,
    }


# ----------------------------------------------------------------------------- sensing


def bench_sensing(graph: RoadGraph, shapes, n_vehicles: int, repeats: int):
    rng = np.random.default_rng(0)
    seg = rng.integers(0, graph.n_segments, n_vehicles)
    # Vehicles spread along their segment polylines (realistic clustering), 10 % on junctions.
    pts = np.empty((n_vehicles, 2))
    for i, e in enumerate(seg):
        shp = shapes[e] if len(shapes[e]) else np.zeros((1, 2))
        k = rng.integers(0, len(shp))
        pts[i] = shp[k] + rng.normal(0, 5.0, 2)
    seg[rng.random(n_vehicles) < 0.1] = -1
    veh = sensing.Vehicles.pad(pts[:, 0], pts[:, 1], seg, rng.random(n_vehicles) < 0.3)
    fn = jax.jit(sensing.crowdsense)
    (local, _), compile_s = compile_and_run(fn, graph, veh)
    ms = 1e3 * median_time(lambda: jax.block_until_ready(fn(graph, veh)), repeats)
    return {"sensing_ms": ms, "sensing_compile_s": compile_s, "sensing_overflow": bool(local.overflow), "vehicles": n_vehicles}


# ----------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print the JSON summary as the last line")
    parser.add_argument("--quick", action="store_true", help="fewer repeats, smaller grid, short data")
    parser.add_argument("--data", default=None, help="npz with rv_rate (runs, T, n) and mask, from `mtjax data collect`")
    args = parser.parse_args(argv)

    from sumo_shell.network import load_network
    from sumo_shell.tools import run_tool

    repeats = 3 if args.quick else 7
    net = load_network(COLORADO_NET)
    graph = net.graph
    summary: dict = {"device": jax.devices()[0].platform, "quick": args.quick}

    log("[route] Colorado Springs, 1000 RV-task pairs")
    col = bench_routing(graph, 1000, repeats, with_networkx=True, with_table=True, n_shortage=64)
    log(json.dumps(col, indent=1))
    summary.update(
        route_vs_networkx=col["vs_networkx"],
        route_vs_scipy=col["vs_scipy"],
        route_sparse_vs_scipy=col["scipy_ms"] / col["jax_sparse_ms"],
        route_ms=col["jax_table_ms"],
        route_compile_s=col["jax_table_compile_s"],
        route_table_build_s=col["table_build_s"],
        route_max_abs_err_m=col["jax_vs_networkx_max_abs_m"],
    )

    grid_n = 20 if args.quick else 60
    log(f"[route] {grid_n} x {grid_n} netgenerate grid, 1000 RV-task pairs, no all-pairs table")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "grid.net.xml"
        run_tool("netgenerate", ["--grid", "--grid.number", str(grid_n), "--no-turnarounds", "-o", str(path)])
        grid = load_network(path).graph
    gr = bench_routing(grid, 1000, repeats, with_networkx=False, with_table=False, n_shortage=64)
    log(json.dumps(gr, indent=1))
    summary.update(
        route_grid_vs_scipy=gr["vs_scipy"],
        route_grid_ms=gr["jax_sparse_ms"],
        route_grid_compile_s=gr["jax_sparse_compile_s"],
        route_grid_segments=grid.n_segments,
    )

    rate, mask, source = load_forecast_data(args.data, args.quick, graph)
    if rate is None:
        log(f"[fit] skipped: {source}")
        summary["fit_vs_var"] = None
    else:
        log(f"[fit] data: {source}, shape {rate.shape}")
        fit_res = bench_fit(graph, rate, mask, 3)
        log(json.dumps(fit_res, indent=1))
        summary.update(fit_res)
        summary["fit_data"] = source

    horizon = 100
    log(f"[rollout] {horizon} steps on Colorado Springs, random stable parameters (values do not change the timing)")
    ro = bench_rollout(graph, _stable_params(graph), horizon, repeats * 3)
    log(json.dumps(ro, indent=1))
    summary.update(
        rollout1_vs_scipy=ro["rollout1_vs_scipy"],
        rollout64_vs_scipy=ro["rollout64_vs_scipy"],
        rollout64_vs_numpy=ro["rollout64_vs_numpy"],
        rollout64_vmap_vs_scipy=ro["scipy64_ms"] / ro["jax_vmap64_ms"],
        rollout64_ms=ro["jax64_ms"],
        rollout_compile_s=ro["rollout64_compile_s"],
    )

    log("[sensing] 3000 vehicles on Colorado Springs")
    se = bench_sensing(graph, net.shapes, 3000, repeats * 3)
    log(json.dumps(se, indent=1))
    summary.update(se)

    if args.json:
        print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
