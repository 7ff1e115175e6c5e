"""Side-by-side timings of the mtjax kernels against networkx, scipy, numpy and statsmodels.

Run ``python -m benchmarks.kernels --json`` (``--quick`` for a smoke run,
``--data DIR`` for a forecasting dataset folder (``dataset.npz`` + ``meta.json``,
see ``mtjax.forecast.dataset``) or ``--data FILE.npz`` for a plain npz).
Ratios are speed-ups: ``reference_time / mtjax_time`` (below 1 = mtjax slower).
Times are medians after compilation, with the mtjax and reference repeats
interleaved (the machine is shared); compile times are reported separately.
The last stdout line is one JSON object.
"""

from __future__ import annotations

import functools
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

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


def interleaved_times(fns: dict, repeats: int) -> dict:
    """Wall times in seconds of each ``fn()``, ``repeats`` rounds with the calls interleaved round-robin.

    Interleaving spreads a noisy neighbour's load over every candidate instead
    of one; each ``fn`` must block until done.
    """
    times: dict = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return times


def interleaved_medians(fns: dict, repeats: int) -> dict:
    """Median of :func:`interleaved_times` per candidate, seconds."""
    return {k: statistics.median(v) for k, v in interleaved_times(fns, repeats).items()}


def paired_ratio(ref: list, mine: list) -> tuple[float, float, float]:
    """Quartiles (25, 50, 75 %) of the per-round speed-ups ``ref[i] / mine[i]``.

    Each round's two calls ran back to back, so a load spike on the shared
    machine hits both and largely cancels in their ratio.
    """
    q = np.percentile(np.asarray(ref) / np.asarray(mine), [25, 50, 75])
    return float(q[0]), float(q[1]), float(q[2])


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
    # Warm: the sweep order depends only on the topology, so it is cached per
    # network (built once, timed separately); cold: rebuilt inside every call.
    order_fn = jax.jit(functools.partial(routing.sweep_order, width=width))
    order, res["sweep_order_compile_s"] = compile_and_run(order_fn, graph)
    warm_fn = jax.jit(lambda g, c, s, d, l, o: routing.score_tasks(g, c, s, d, l, width=width, max_sources=n_shortage, order=o))
    got_warm, res["jax_sparse_warm_compile_s"] = compile_and_run(warm_fn, *args, order)
    med = interleaved_medians(
        {
            "cold": lambda: jax.block_until_ready(sparse_fn(*args)),
            "warm": lambda: jax.block_until_ready(warm_fn(*args, order)),
            "order": lambda: jax.block_until_ready(order_fn(graph)),
            "scipy": lambda: scipy_scores(csr, csr_t, length, cur, sh, dst, curr),
        },
        repeats,
    )
    res["jax_sparse_ms"] = 1e3 * med["cold"]
    res["jax_sparse_warm_ms"] = 1e3 * med["warm"]
    res["sweep_order_build_ms"] = 1e3 * med["order"]
    t_scipy = med["scipy"]
    ref = scipy_scores(csr, csr_t, length, cur, sh, dst, curr)
    res["scipy_ms"] = 1e3 * t_scipy
    res["jax_sparse_vs_scipy_max_abs_m"] = float(np.max(np.abs(np.asarray(got_sparse) - ref)))
    res["jax_sparse_warm_vs_scipy_max_abs_m"] = float(np.max(np.abs(np.asarray(got_warm) - ref)))
    res["sparse_vs_scipy"] = t_scipy / med["cold"]
    res["sparse_warm_vs_scipy"] = t_scipy / med["warm"]
    t_jax = med["cold"]

    if with_table:
        table_fn = jax.jit(functools.partial(routing.distance_table, width=width))  # order built in-kernel
        table, res["table_build_s"] = compile_and_run(table_fn, graph)  # once per network (compile + all pairs)
        table_score = jax.jit(lambda g, c, s, d, l, t: routing.score_tasks_mm(g, c, s, d, l, table=t))
        got_mm, res["jax_table_compile_s"] = compile_and_run(table_score, *args, table)
        tab = interleaved_medians(
            {
                "table": lambda: jax.block_until_ready(table_score(*args, table)),
                "scipy": lambda: scipy_scores(csr, csr_t, length, cur, sh, dst, curr),
            },
            repeats,
        )
        res["jax_table_ms"] = 1e3 * tab["table"]
        res["scipy_ms_table_run"] = 1e3 * tab["scipy"]
        t_scipy = tab["scipy"]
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
        out, res[f"rollout{b}_compile_s"] = compile_and_run(fn, params, graph, arg)
        fns = {
            "jax": lambda: jax.block_until_ready(fn(params, graph, arg)),
            "scipy": scipy_loop,
            "numpy": numpy_loop,
        }
        if b > 1:
            fns["vmap"] = lambda: jax.block_until_ready(vm(params, graph, varg))
        for _ in range(2):  # warm caches and allocators before timing
            for f in fns.values():
                f()
        raw = interleaved_times(fns, repeats)
        med = {k: statistics.median(v) for k, v in raw.items()}
        lo, mid, hi = paired_ratio(raw["scipy"], raw["jax"])
        res[f"rollout{b}_vs_scipy_paired_median"] = mid
        res[f"rollout{b}_vs_scipy_paired_iqr"] = [lo, hi]
        res[f"rollout{b}_repeats"] = repeats
        if b > 1:
            res["jax_vmap64_ms"] = 1e3 * med["vmap"]
        res[f"jax{b}_ms"] = 1e3 * med["jax"]
        res[f"numpy{b}_ms"] = 1e3 * med["numpy"]
        res[f"scipy{b}_ms"] = 1e3 * med["scipy"]
        ref = scipy_loop()
        mine = np.asarray(out)
        mine = mine[:, :, None] if b == 1 else mine
        res[f"rollout{b}_max_abs_diff"] = float(np.max(np.abs(mine - ref)))
        res[f"rollout{b}_vs_scipy"] = res[f"scipy{b}_ms"] / res[f"jax{b}_ms"]
        res[f"rollout{b}_vs_numpy"] = res[f"numpy{b}_ms"] / res[f"jax{b}_ms"]
    return res


# ----------------------------------------------------------------------------- fit


class ForecastData(NamedTuple):
    """RV-rate series for the fit benchmark, already split.

    Attributes:
      train_rate, test_rate: ``(R, T, n) float32`` fractions (0 where masked).
      train_mask, test_mask: ``(R, T, n) bool``.
      source: one line saying where the data came from.
      split: one line saying what went where.
    """

    train_rate: np.ndarray
    train_mask: np.ndarray
    test_rate: np.ndarray
    test_mask: np.ndarray
    source: str
    split: str


def _split_arrays(rate: np.ndarray, mask: np.ndarray, source: str) -> ForecastData:
    """By run as ``mtjax.forecast.dataset.split_by_run`` (>= 3 runs), else 70 / 30 along time."""
    runs, t, _ = rate.shape
    if runs >= 3:
        n_test, n_val = max(1, round(0.2 * runs)), max(1, round(0.1 * runs))
        n_train = runs - n_test - n_val
        desc = f"by run: runs 0-{n_train - 1} train, last {n_test} test (validation runs unused)"
        return ForecastData(rate[:n_train], mask[:n_train], rate[-n_test:], mask[-n_test:], source, desc)
    split = int(0.7 * t)
    desc = f"by time ({runs} run(s)): steps 0-{split - 1} train, {split}-{t - 1} test"
    return ForecastData(rate[:, :split], mask[:, :split], rate[:, split:], mask[:, split:], source, desc)


def _npz_problem(rate: np.ndarray, mask: np.ndarray, graph: RoadGraph) -> str | None:
    """Why an ``(R, T, n)`` rate / bool mask pair cannot be benchmarked on ``graph``, or None."""
    if rate.ndim != 3 or mask.shape != rate.shape or mask.dtype != np.bool_:
        return (f"rv_rate {rate.shape} and mask {mask.shape} ({mask.dtype}) must share one (runs, steps, segments) "
                "shape, the mask boolean or 0/1")
    if rate.shape[2] != graph.n_segments:
        return f"{rate.shape[2]} segments, the benchmark's graph (Colorado Springs) has {graph.n_segments}"
    if rate.shape[1] < 4:
        return f"{rate.shape[1]} steps per run; the split needs at least 4"
    seen = np.where(mask.astype(bool), rate, 0.0)
    if not np.isfinite(seen).all():
        return f"rv_rate holds {int(np.sum(~np.isfinite(seen)))} NaN/inf values where mask is True"
    if seen.min() < 0 or seen.max() > 1 + 1e-5:
        return "rv_rate holds values outside [0, 1] where mask is True (a fraction of RVs)"
    if not (mask[:, :-1] & mask[:, 1:]).any():
        return "no segment is observed at two consecutive steps (mask): nothing to fit or score"
    return None


def load_forecast_data(data: str | None, quick: bool, graph: RoadGraph) -> ForecastData | str:
    """The --data dataset folder or npz file, else a small real SUMO collection; a reason string if none."""
    if data and Path(data).is_dir():
        from mtjax.forecast.dataset import load_dataset, split_by_run

        ds = load_dataset(data)
        if ds.n_segments != graph.n_segments:
            return f"dataset {data} has {ds.n_segments} segments, graph {graph.n_segments}"
        parts = split_by_run(ds)
        rate = lambda d: np.asarray(d.est_rv_rate, np.float32)  # noqa: E731
        mask = lambda d: np.asarray(d.est_mask, bool)  # noqa: E731
        source = f"dataset {data} ({ds.n_runs} runs x {ds.n_steps} steps, {ds.scenario})"
        split = parts.description + " (validation runs unused)"
        return ForecastData(rate(parts.train), mask(parts.train), rate(parts.test), mask(parts.test), source, split)
    if data and Path(data).exists():
        try:
            with open(data, "rb") as fh, np.load(fh, allow_pickle=False) as f:
                rate = f["rv_rate"] if "rv_rate" in f else f["est_rv_rate"]
                mask = f["mask"] if "mask" in f else f["est_mask"]
                rate, mask = np.asarray(rate), np.asarray(mask)
        except (OSError, EOFError, ValueError, AttributeError, TypeError, KeyError) as exc:  # not a zip of plain arrays
            return f"not an .npz of arrays rv_rate (or est_rv_rate) and mask (or est_mask) ({type(exc).__name__})"
        if rate.ndim == 2:  # one run
            rate, mask = rate[None], mask[None] if mask.ndim == 2 else mask
        mask = mask.astype(bool) if mask.dtype.kind in "biuf" else mask  # a 0/1 float mask reads as before
        problem = _npz_problem(rate, mask, graph)
        if problem:
            return problem
        return _split_arrays(rate.astype(np.float32), mask, f"file {data}")
    if data:
        return f"--data {data} does not exist"
    try:
        from sumo_shell.collect import collect_rv_rate
    except ImportError:
        return "sumo_shell.collect.collect_rv_rate not available"
    runs, steps = (2, 300) if quick else (4, 1000)
    log(f"[fit] no --data: collecting {runs} x {steps} steps of real SUMO data (Colorado Springs)")
    rates, masks = [], []
    for seed in range(runs):
        rate, mask = collect_rv_rate(COLORADO_NET, COLORADO_ROUTES, steps, seed)
        rates.append(rate)
        masks.append(mask)
    rate, mask = np.stack(rates).astype(np.float32), np.stack(masks).astype(bool)
    if rate.shape[-1] != graph.n_segments:
        return f"collected data has {rate.shape[-1]} segments, graph {graph.n_segments}"
    return _split_arrays(rate, mask, f"sumo_shell.collect.collect_rv_rate {runs} runs x {steps} steps")


FIT_WARMUP = 5  # untimed fit calls after compilation (bench_fit)
VAR_REPEATS = 3  # statsmodels VAR(1) fits timed (bench_fit)
VAR_SETTLE_S = 1.0  # pause after the VAR fits, so OpenBLAS's spinning threads do not slow the fits timed next


def bench_fit(graph: RoadGraph, data: ForecastData, repeats: int):
    from statsmodels.tsa.api import VAR

    train = np.where(data.train_mask, np.nan_to_num(data.train_rate), 0.0).astype(np.float32)
    test = np.where(data.test_mask, np.nan_to_num(data.test_rate), 0.0).astype(np.float32)
    mtrain, mtest = data.train_mask, data.test_mask
    runs, t, n = train.shape
    width = routing.max_degree(graph)
    # The graph is a traced argument here, so the in-degree buckets are passed
    # as static counts (a concrete graph computes them itself). chunk is the
    # accumulation block in transitions: 512 measured best on this 2-core CPU
    # (256 and 1024 within 10 %).
    chunk = 512
    buckets = propagation.degree_buckets(graph, width)
    fit_fn = jax.jit(functools.partial(propagation.fit, width=width, chunk=chunk, buckets=buckets))
    # Host-to-device copies are made once, outside the timed calls (VAR gets its array ready too).
    train_d, mtrain_d = jax.block_until_ready((jnp.asarray(train), jnp.asarray(mtrain)))
    params, first_call_s = compile_and_run(fit_fn, graph, train_d, mtrain_d)

    # statsmodels VAR(1) with a constant on the same training runs, concatenated
    # (VAR takes one series: runs - 1 of its transitions cross a run boundary).
    endog = train.reshape(-1, n).astype(np.float64)
    keep = endog.std(axis=0) > 0  # VAR rejects constant columns
    # Steady state on both sides, as a sweep that fits many datasets of one shape sees it: the fit's
    # first calls after compilation run slower (measured 9-12 ms, then 5-7 on the default data), so
    # FIT_WARMUP untimed calls come first; then `repeats` timed fits, the VAR fits (VAR_REPEATS,
    # median), a pause of VAR_SETTLE_S and `repeats` more timed fits. The pause: after a VAR fit,
    # OpenBLAS's threads spin-wait on both cores for about 0.1 s, and fits timed then took 10-15 ms
    # instead of 5 (measured; with OPENBLAS_NUM_THREADS=1 they did not slow down).
    fit_times: list[float] = []

    def fit_once() -> float:
        t0 = time.perf_counter()
        jax.block_until_ready(fit_fn(graph, train_d, mtrain_d))
        return time.perf_counter() - t0

    first_run_s = fit_once()
    for _ in range(FIT_WARMUP - 1):
        fit_once()
    fit_times += [fit_once() for _ in range(max(repeats, 1))]
    var_times = []
    for _ in range(VAR_REPEATS):  # about a minute each at 28k rows x 400 columns
        t0 = time.perf_counter()
        var = VAR(endog[:, keep]).fit(1, trend="c")
        var_times.append(time.perf_counter() - t0)
    time.sleep(VAR_SETTLE_S)
    fit_times += [fit_once() for _ in range(max(repeats, 1))]
    fit_s, var_s = statistics.median(fit_times), statistics.median(var_times)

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
        "fit_rows": int(runs * (t - 1)),
        "fit_train_shape": list(train.shape),
        "fit_test_shape": list(test.shape),
        "fit_split": data.split,
        "fit_chunk": chunk,
        "fit_repeats": len(fit_times),
        "fit_s": fit_s,
        "fit_compile_s": max(first_call_s - fit_s, 0.0),
        "fit_first_call_s": first_call_s,
        "fit_first_run_s": first_run_s,
        "fit_warmup_calls": FIT_WARMUP,
        "var_fit_s": var_s,
        "var_fit_first_s": var_times[0],
        "var_repeats": len(var_times),
        "var_columns": int(keep.sum()),
        "test_mae_1step_ours": mae_ours,
        "test_mae_1step_var": mae_var,
        "fit_vs_var": var_s / fit_s,
        # the cold pair: the first fit after compilation against the first VAR fit
        "fit_vs_var_first_runs": var_times[0] / first_run_s,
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


PARTS = ("route", "fit", "rollout", "sensing")


def main(argv: list[str] | None = None) -> int:
    from experiments.validate import OneLineParser

    parser = OneLineParser(prog="python -m benchmarks.kernels", description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print the JSON summary as the last line")
    parser.add_argument("--quick", action="store_true", help="fewer repeats, smaller grid, short data")
    parser.add_argument(
        "--data",
        default=None,
        help="dataset folder (dataset.npz + meta.json, mtjax.forecast.dataset) or npz with rv_rate/est_rv_rate (runs, T, n) and mask/est_mask",
    )
    parser.add_argument(
        "--only",
        default=",".join(PARTS),
        help=f"comma-separated parts to run, of {', '.join(PARTS)} (default: all)",
    )
    args = parser.parse_args(argv)
    parts = [p.strip() for p in args.only.split(",") if p.strip()]
    unknown = [p for p in parts if p not in PARTS]
    if unknown or not parts:
        parser.error(f"--only: unknown part {unknown[0]!r} (choose from {', '.join(PARTS)})" if unknown
                     else "--only: name at least one part")

    if args.data and not Path(args.data).exists():  # checked before the other parts run
        parser.error(f"--data {args.data} does not exist")
    from sumo_shell.network import load_network

    repeats = 3 if args.quick else 7
    net = load_network(COLORADO_NET)
    graph = net.graph
    summary: dict = {"device": jax.devices()[0].platform, "quick": args.quick}

    if "route" in parts:
        _route_parts(graph, repeats, args.quick, summary)
    if "fit" in parts:
        try:
            _fit_part(graph, args.data, args.quick, summary)
        except DataArgError as exc:
            sys.stderr.write(f"python -m benchmarks.kernels: error: {exc}\n")
            return 2
    if "rollout" in parts:
        _rollout_part(graph, repeats, summary)
    if "sensing" in parts:
        log("[sensing] 3000 vehicles on Colorado Springs")
        se = bench_sensing(graph, net.shapes, 3000, repeats * 3)
        log(json.dumps(se, indent=1))
        summary.update(se)

    if args.json:
        print(json.dumps(summary))
    return 0


def _route_parts(graph: RoadGraph, repeats: int, quick: bool, summary: dict) -> None:
    from sumo_shell.network import load_network
    from sumo_shell.tools import run_tool

    log("[route] Colorado Springs, 1000 RV-task pairs")
    col = bench_routing(graph, 1000, repeats, with_networkx=True, with_table=True, n_shortage=64)
    log(json.dumps(col, indent=1))
    summary.update(
        route_vs_networkx=col["vs_networkx"],
        route_vs_scipy=col["vs_scipy"],
        route_sparse_vs_scipy=col["sparse_vs_scipy"],
        route_ms=col["jax_table_ms"],
        route_compile_s=col["jax_table_compile_s"],
        route_table_build_s=col["table_build_s"],
        route_max_abs_err_m=col["jax_vs_networkx_max_abs_m"],
    )

    grid_n = 20 if quick else 60
    log(f"[route] {grid_n} x {grid_n} netgenerate grid, 1000 RV-task pairs, no all-pairs table")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "grid.net.xml"
        run_tool("netgenerate", ["--grid", "--grid.number", str(grid_n), "--no-turnarounds", "-o", str(path)])
        grid = load_network(path).graph
    gr = bench_routing(grid, 1000, repeats, with_networkx=False, with_table=False, n_shortage=64)
    log(json.dumps(gr, indent=1))
    summary.update(
        # As the product scores without a table (mtjax.rv_side builds the sweep order once per network,
        # as scipy's CSR matrix is built once): the order cached. _cold_: rebuilt inside every call.
        route_grid_vs_scipy=gr["sparse_warm_vs_scipy"],
        route_grid_cold_vs_scipy=gr["vs_scipy"],
        route_grid_warm_vs_scipy=gr["sparse_warm_vs_scipy"],
        route_grid_ms=gr["jax_sparse_ms"],
        route_grid_warm_ms=gr["jax_sparse_warm_ms"],
        route_grid_scipy_ms=gr["scipy_ms"],
        route_grid_sweep_order_ms=gr["sweep_order_build_ms"],
        route_grid_compile_s=gr["jax_sparse_compile_s"],
        route_grid_segments=grid.n_segments,
    )



class DataArgError(ValueError):
    """``--data`` names something the fit benchmark cannot read (printed as one line, exit 2)."""


def _fit_part(graph: RoadGraph, data_arg: str | None, quick: bool, summary: dict) -> None:
    try:
        data = load_forecast_data(data_arg, quick, graph)
    except (OSError, EOFError, ValueError, KeyError) as exc:  # DatasetError, an empty, pickled or arrayless npz
        if data_arg:
            msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
            raise DataArgError(f"--data {data_arg}: {msg}") from None
        raise
    if isinstance(data, str) and data_arg:  # the user's --data: not a skip but an error
        raise DataArgError(f"--data {data_arg}: {data}")
    if isinstance(data, str):
        log(f"[fit] skipped: {data}")
        summary["fit_vs_var"] = None
    else:
        log(f"[fit] data: {data.source}; {data.split}; train {data.train_rate.shape}, test {data.test_rate.shape}")
        fit_res = bench_fit(graph, data, 9)
        log(json.dumps(fit_res, indent=1))
        summary.update(fit_res)
        summary["fit_data"] = data.source


def _rollout_part(graph: RoadGraph, repeats: int, summary: dict) -> None:
    horizon = 100
    log(f"[rollout] {horizon} steps on Colorado Springs, random stable parameters (values do not change the timing)")
    ro = bench_rollout(graph, _stable_params(graph), horizon, repeats * 9)  # cheap: many rounds for a steady median
    log(json.dumps(ro, indent=1))
    summary.update(
        rollout1_vs_scipy=ro["rollout1_vs_scipy"],
        rollout64_vs_scipy=ro["rollout64_vs_scipy"],
        rollout64_vs_scipy_paired_median=ro["rollout64_vs_scipy_paired_median"],
        rollout64_vs_scipy_paired_iqr=ro["rollout64_vs_scipy_paired_iqr"],
        rollout64_vs_numpy=ro["rollout64_vs_numpy"],
        rollout64_vmap_vs_scipy=ro["scipy64_ms"] / ro["jax_vmap64_ms"],
        rollout64_ms=ro["jax64_ms"],
        rollout_compile_s=ro["rollout64_compile_s"],
    )


if __name__ == "__main__":
    sys.exit(main())
