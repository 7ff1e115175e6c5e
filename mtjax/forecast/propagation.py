"""Graph-propagation forecaster: ``X_{t+1}[e] = a_e X_t[e] + sum_p alpha_p X_t[p] + c_e``.

The paper's model is a per-segment linear combination of the predecessors'
state plus an intercept, fitted by least squares (minimum residual sum of
squares). We add a **self term** ``a_e X_t[e]`` by default (``self_loop=True``):
RV rates are strongly persistent, and without it a segment's forecast would
ignore its own present state (the paper's "linear combination of X_t[p] and
the traffic flow of e's predecessor" reads either way). ``self_loop=False``
gives the paper's formula literally.

With ``F`` features every feature has its own coefficients (no mixing
across features): ``alpha`` is per arc *and* feature.

Fit: for each segment, a least-squares problem over the training
transitions whose target (and, with ``observed_inputs``, every regressor) is
observed; optionally a Huber loss by iteratively reweighted least squares.
Segments are grouped by in-degree (most road segments have one predecessor),
and each group gets only as many regressor columns as it needs. The
per-segment moment sums of ``[regressors, target]`` are accumulated in one
pass over blocks of transitions: each block is sliced from the time-major
series and transposed in cache to a ``(F*n, c)`` layout (row gathers, sums
along the contiguous axis), around a fixed per-segment shift that keeps
float32 accurate; the exact weighted centring follows, so the intercept is
unpenalised. One batched ``solve`` per group; a ridge term
``ridge * mean(diag)`` keeps rank-deficient segments (constant or duplicated
predecessors) solvable and tends to the minimum-norm least-squares solution
as ``ridge -> 0``.

Predict gathers over the padded predecessor table (no dense adjacency). The
rollout fills one preallocated ``(H, ...)`` buffer in place; :func:`rollout_many` keeps the batch on the
trailing axis (in and out), which measured faster than ``vmap`` over
:func:`rollout` on CPU.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mtjax.files import atomic_write
from mtjax.forecast.linsolve import huber_threshold, lu_solve_batched
from mtjax.graph import RoadGraph, max_degree, padded_neighbours

__all__ = ["PropagationParams", "degree_buckets", "fit", "predict", "rollout", "rollout_many", "arc_weights", "save", "load"]


class PropagationParams(NamedTuple):
    """Fitted coefficients (a pytree; save with :func:`save`).

    Coefficients are kept in the padded predecessor layout (a gather per
    step, measured several times faster on CPU than a segment sum over arcs);
    :func:`arc_weights` gives them per arc.

    Attributes:
      neighbours: ``(n_segments, W) int32`` predecessor table (the segment
        itself where padded).
      weight: ``(n_segments, W, F) float32`` ``alpha_p`` per predecessor slot
        (0 where padded).
      self_weight: ``(n_segments, F) float32`` self term (0 if
        ``self_loop=False``).
      intercept: ``(n_segments, F) float32`` ``c_e``.
      n_obs: ``(n_segments,) int32`` transitions used in the fit. A segment
        with fewer than its coefficients (regressors + 1) holds its value
        (self term 1, the rest 0: CONST), or predicts 0 without a self term.
    """

    neighbours: jnp.ndarray
    weight: jnp.ndarray
    self_weight: jnp.ndarray
    intercept: jnp.ndarray
    n_obs: jnp.ndarray


def _as_runs(series: jnp.ndarray) -> jnp.ndarray:
    x = jnp.asarray(series, jnp.float32)
    if x.ndim == 2:  # (T, n)
        return x[None, :, :, None]
    if x.ndim == 3:  # (R, T, n): the layout of `mtjax data collect`
        return x[..., None]
    if x.ndim == 4:  # (R, T, n, F)
        return x
    raise ValueError(f"series must be (T, n), (R, T, n) or (R, T, n, F); got shape {x.shape}")


def degree_buckets(graph: RoadGraph, width: int | None = None) -> tuple[int, ...]:
    """Static ``counts[d]``: the number of segments with ``d`` predecessors (host only).

    In-degrees are clipped to ``width`` (the predecessor table keeps at most
    ``width`` per segment). Pass the result as ``fit(..., buckets=...)`` when
    ``fit`` is jitted with the graph as a traced argument; with a concrete
    graph ``fit`` computes it itself.

    Raises:
      ValueError: if the graph is traced.
    """
    if isinstance(graph.receivers, jax.core.Tracer):
        raise ValueError("graph is traced: call degree_buckets outside jit and pass the result as buckets=")
    w = max_degree(graph) if width is None else int(width)
    indeg = np.minimum(np.bincount(np.asarray(graph.receivers), minlength=graph.n_segments), w)
    return tuple(int(c) for c in np.bincount(indeg, minlength=w + 1))


def _upper_pairs(k: int) -> list[tuple[int, int]]:
    """Index pairs ``(a, b)``, ``a <= b``, of the upper triangle of a ``(k+1, k+1)`` moment matrix of ``[z, y]``.

    The target's own square ``(k, k)`` is left out: the solve never reads it.
    """
    return [(a, b) for a in range(k + 1) for b in range(a, k + 1) if a < k]


class _Bucket(NamedTuple):
    """Segments that share one regressor count ``k`` (host-static shape)."""

    rows: jnp.ndarray  # (m,) int32 segment indices
    nb: jnp.ndarray  # (m, k) int32 regressor segments (self first with self_loop)
    nbm: jnp.ndarray  # (m, k) bool regressor valid


def _buckets(pred, pmask, counts: tuple[int, ...], self_loop: bool) -> list[_Bucket]:
    """Splits segments by (clipped) in-degree into buckets of static sizes.

    Degrees 0 and 1 share a bucket (one predecessor slot); a bucket holding
    under 1/16 of the segments joins the next wider one (fewer reductions to
    compile, little padding added).
    """
    n, w = pred.shape
    order = jnp.argsort(pmask.sum(1), stable=True).astype(jnp.int32)
    spans: list[list[int]] = []  # [count, width] per bucket, narrowest first
    for d, cnt in enumerate(counts):
        wd = min(max(d, 1), w)
        if cnt and spans and spans[-1][1] == wd:
            spans[-1][0] += cnt
        elif cnt:
            spans.append([cnt, wd])
    merged: list[list[int]] = []
    for cnt, wd in spans:
        if merged and merged[-1][0] * 16 < n:
            merged[-1] = [merged[-1][0] + cnt, wd]
        else:
            merged.append([cnt, wd])
    if len(merged) > 1 and merged[-1][0] * 16 < n:
        merged[-2:] = [[merged[-2][0] + merged[-1][0], merged[-1][1]]]
    out, start = [], 0
    for cnt, wd in merged:
        rows = order[start:start + cnt]
        start += cnt
        nb, nbm = pred[rows, :wd], pmask[rows, :wd]
        if self_loop:
            nb = jnp.concatenate([rows[:, None], nb], axis=1)
            nbm = jnp.concatenate([jnp.ones((cnt, 1), bool), nbm], axis=1)
        out.append(_Bucket(rows, nb, nbm))
    return out


def fit(
    graph: RoadGraph,
    series: jnp.ndarray,
    mask: jnp.ndarray | None = None,
    *,
    self_loop: bool = True,
    ridge: float = 1e-5,
    width: int | None = None,
    chunk: int = 512,
    observed_inputs: bool = True,
    huber: float | jax.Array | None = None,
    iterations: int = 6,
    buckets: tuple[int, ...] | None = None,
) -> PropagationParams:
    """Least-squares (or Huber) fit of the propagation model, one problem per segment.

    Args:
      graph: the road graph (``n`` segments).
      series: ``(T, n)``, ``(R, T, n)`` or ``(R, T, n, F)`` float32 (e.g. RV
        rates, fractions). Runs ``R`` are separate simulations: no transition
        crosses from one run into the next.
      mask: same leading shape ``(T, n)`` / ``(R, T, n)`` bool, True where
        observed. A transition ``t -> t+1`` of segment ``e`` is used only if
        ``X_{t+1}[e]`` is observed and (with ``observed_inputs``) every
        regressor ``X_t[.]`` is too (all features share the mask). ``None``:
        all observed. With ``observed_inputs``, a NaN counts as unobserved.
      self_loop: static; include the self term ``a_e X_t[e]``.
      ridge: relative ridge ``ridge * mean(diag(Gram))`` (static float).
      width: static predecessor-table width (default: largest in-degree;
        required under ``jit`` with a traced graph).
      chunk: static number of transitions per accumulation block.
      observed_inputs: static; if False only the target ``X_{t+1}[e]`` has to
        be observed and the regressors are taken as given (e.g. a series whose
        gaps were filled, which is what the model is fed when forecasting).
      huber: Huber threshold (in units of the series, > 0; a float or a
        traced scalar, so one compilation serves every threshold) or ``None``
        for plain least squares. Huber is fitted by iteratively reweighted least
        squares (row weight ``min(1, huber / |residual|)``), starting from the
        least-squares fit: robust to the jumps of a crowdsensed estimate and
        closer to the median, which is what MAE scores.
      iterations: static number of reweighting passes when ``huber`` is set.
      buckets: static :func:`degree_buckets` of the graph. Segments are then
        fitted in groups of equal in-degree, each with only as many
        regressors as it has (most road segments have one predecessor, the
        widest a few): about 3x less work on Colorado Springs. Computed here
        when the graph is concrete; with a traced graph and ``None`` every
        segment gets ``width`` regressor slots (same numbers, slower). Wrong
        counts for a traced graph drop predecessors: take them from
        :func:`degree_buckets` of the same graph.

    Returns:
      :class:`PropagationParams`.
    """
    x = _as_runs(series)
    r, t, n, f = x.shape
    if n != graph.n_segments:
        raise ValueError(f"series has {n} segments, graph has {graph.n_segments}")
    if t < 2:
        raise ValueError(f"series needs at least 2 time steps per run, got {t}")
    concrete = not isinstance(graph.receivers, jax.core.Tracer)
    widest = max_degree(graph) if concrete or width is None else None  # read once (traced, no width: its error)
    w = widest if width is None else int(width)
    if widest is not None and w < widest:
        raise ValueError(f"width {w} is below the graph's largest in-degree {widest}: predecessors "
                         "would be dropped (leave width out, or pass max_degree(graph))")
    if concrete:
        own = degree_buckets(graph, w)
        if buckets is not None and tuple(buckets) != own:
            raise ValueError(f"buckets {tuple(buckets)} do not match this graph's in-degree counts {own}")
        buckets = own
    elif buckets is None:
        buckets = (0,) * w + (n,)
    if sum(buckets) != n or len(buckets) != w + 1:
        raise ValueError(f"buckets must hold {w + 1} counts summing to {n} segments, got {tuple(buckets)}")
    m = None if mask is None else jnp.broadcast_to(jnp.asarray(mask, bool), (r, t, n))
    robust = huber is not None
    delta = huber_threshold(huber)
    # One compiled call (inlined under an outer jit): called eagerly, the op-by-op setup took ~16 s.
    return _fit_compiled(graph, x, m, delta, self_loop=bool(self_loop), ridge=float(ridge), width=w, chunk=int(chunk),
                         observed_inputs=bool(observed_inputs), robust=robust, iterations=int(iterations),
                         buckets=tuple(int(b) for b in buckets))


@functools.partial(jax.jit, static_argnames=("self_loop", "ridge", "width", "chunk", "observed_inputs", "robust",
                                             "iterations", "buckets"))
def _fit_compiled(graph: RoadGraph, x: jnp.ndarray, mask: jnp.ndarray | None, huber: jnp.ndarray, *, self_loop: bool,
                  ridge: float, width: int, chunk: int, observed_inputs: bool, robust: bool, iterations: int,
                  buckets: tuple[int, ...]) -> PropagationParams:
    """:func:`fit` on checked inputs: ``x (R, T, n, F)``, ``mask (R, T, n)`` or ``None``, ``huber ()``
    (read only when ``robust``)."""
    r, t, n, f = x.shape
    pred, pmask, _ = padded_neighbours(graph, width=width)
    groups = _buckets(pred, pmask, tuple(buckets), self_loop)

    rows = r * t  # the runs laid end to end; transition (i, i+1) is valid unless i ends a run
    flat_x = x.reshape(rows, n, f)
    # With observed_inputs a value that is not finite counts as unobserved, with or without a mask.
    nan_mask = observed_inputs
    if mask is not None:
        m = mask.reshape(rows, n)
    if nan_mask:  # one array carries both: NaN where unobserved (the mask, or any feature not finite)
        finite = jnp.all(jnp.isfinite(flat_x), axis=-1, keepdims=True)
        data = jnp.where((m[..., None] & finite) if mask is not None else finite, flat_x, jnp.nan)
        seen = ~jnp.isnan(data)
    else:
        data = flat_x
        seen = jnp.isfinite(flat_x) & (m[..., None] if mask is not None else True)
    # A fixed per-segment shift (the mean where observed), subtracted block by block (one pass over
    # the series fewer), keeps the one-pass float32 moment sums accurate; the exact weighted centring
    # is applied afterwards, which leaves the intercept unpenalised.
    shift = jnp.sum(jnp.where(seen, data, 0.0), axis=0) / jnp.maximum(jnp.sum(seen, axis=0, dtype=jnp.float32), 1)
    c = max(1, min(int(chunk), rows - 1))  # transitions per block
    n_blocks = -(-(rows - 1) // c)
    ends_run = (jnp.arange(rows) % t) == t - 1

    def block(i):
        """Block ``i``: the series ``(F*n, c+1)``, the target mask ``(n, c+1)`` (or None), row valid ``(c,)``.

        The last block is shifted back to end at the last transition; rows it
        repeats from the block before are marked invalid.
        """
        st = jnp.minimum(i * c, rows - 1 - c)
        b = jax.lax.dynamic_slice_in_dim(data, st, c + 1) - shift[None]  # (c+1, n, F), rows major
        b = jnp.transpose(b, (2, 1, 0)).reshape(f * n, c + 1)  # a small transpose, cache-resident
        valid = ~jax.lax.dynamic_slice_in_dim(ends_run, st, c) & (st + jnp.arange(c) >= i * c)
        ob = jax.lax.dynamic_slice_in_dim(m, st, c + 1).T if (mask is not None and not nan_mask) else None
        return b, ob, valid

    # Row indices into a block's (F*n, c+1) layout, per bucket: regressors (F*m, k), their mask, own rows (F*m,).
    feat = n * jnp.arange(f, dtype=jnp.int32)
    flat = [((g.nb[None] + feat[:, None, None]).reshape(-1, g.nb.shape[1]), jnp.tile(g.nbm, (f, 1)),
             (g.rows[None] + feat[:, None]).reshape(-1)) for g in groups]
    off = 1 if self_loop else 0

    def columns(gi: int, b, ob, valid):
        """Regressor columns ``k x (F*m, c)`` (0 where padded or unobserved), the target, row weights ``(F*m, c)``.

        A segment's own rows are gathered once over ``c+1`` steps: the self
        term is their first ``c``, the target their last ``c``. With NaN
        marking unobserved entries, validity is read from the gathered values
        themselves (feature 0; features share the mask): no mask gathers.
        """
        g, (flat_nb, nbm_f, flat_rows) = groups[gi], flat[gi]
        ms, k = g.nb.shape
        own = b[flat_rows]  # (F*m, c+1)
        cols = ([own[:, :-1]] if self_loop else []) + [b[flat_nb[:, j], :-1] for j in range(off, k)]
        y = own[:, 1:]
        ok = valid[None, :]
        if nan_mask:
            seen_own = ~jnp.isnan(own[:ms])
            ok = ok & seen_own[:, 1:] & (seen_own[:, :-1] if self_loop else True)
            for j in range(off, k):
                ok = ok & (~jnp.isnan(cols[j][:ms]) | ~g.nbm[:, j:j + 1])
        elif ob is not None:
            ok = ok & ob[g.rows, 1:]
        ok = jnp.broadcast_to(ok, (ms, c))
        okf = jnp.tile(ok, (f, 1))
        # Zero wherever the row is not used, so the 0/1-weighted sums need no weight stream (and a NaN of an
        # unused row never reaches them): where ok, every regressor and the target are observed.
        cols = [jnp.where(nbm_f[:, j:j + 1] & okf, a, 0.0) for j, a in enumerate(cols)]
        return cols + [jnp.where(okf, y, 0.0)], okf.astype(jnp.float32)

    def moments(fits):
        """Per bucket weighted sums ``S0 (F*m,)``, ``S1 (k+1, F*m)``, ``S2 (pairs, F*m)`` of ``[z, y]``."""

        def body(i, carry):
            b, ob, valid = block(i)
            out = []
            for gi, (g, (s0, s1, s2)) in enumerate(zip(groups, carry)):
                k = g.nb.shape[1]
                # Materialised once per block: left to fusion, every reduction below recomputed the gathers.
                u, wf = jax.lax.optimization_barrier(columns(gi, b, ob, valid))
                if fits is None:  # 0/1 weights, and the columns are 0 where the weight is: plain sums
                    wu = u
                else:
                    cf, ic = fits[gi]
                    res = u[k] - ic
                    for j in range(k):
                        res = res - cf[:, j:j + 1] * u[j]
                    wf = wf * jnp.minimum(1.0, huber / jnp.maximum(jnp.abs(res), 1e-12))
                    wu = [wf * a for a in u]
                # One fused multiply-reduce per column pair, along the contiguous axis.
                out.append((s0 + wf.sum(1), s1 + jnp.stack([a.sum(1) for a in wu]),
                            s2 + jnp.stack([jnp.sum(wu[a] * u[b], axis=1) for a, b in _upper_pairs(k)])))
            return tuple(out)

        init = []
        for g in groups:
            mf, k = f * g.rows.shape[0], g.nb.shape[1]
            init.append((jnp.zeros((mf,)), jnp.zeros((k + 1, mf)), jnp.zeros((len(_upper_pairs(k)), mf))))
        return jax.lax.fori_loop(0, n_blocks, body, tuple(init))

    def solve(g: _Bucket, s0, s1, s2):
        """``coef (m, F, k)`` and shifted ``icpt (m, F)`` from one bucket's sums."""
        mseg, k = g.nb.shape
        full = [[None] * (k + 1) for _ in range(k + 1)]
        full[k][k] = jnp.zeros_like(s2[0])  # the target's square (not summed, never read)
        for p, (a, b) in enumerate(_upper_pairs(k)):
            full[a][b] = full[b][a] = s2[p]
        s2 = jnp.transpose(jnp.stack([jnp.stack(row) for row in full]).reshape(k + 1, k + 1, f, mseg), (3, 2, 0, 1))
        s1 = jnp.transpose(s1.reshape(k + 1, f, mseg), (2, 1, 0))
        s0 = s0.reshape(f, mseg).T
        safe = jnp.maximum(s0, 1e-12)
        mean = s1 / safe[..., None]  # (m, F, k+1)
        cov = s2 - s1[..., :, None] * mean[..., None, :]
        a, b = cov[..., :k, :k], cov[..., :k, k]
        diag = jnp.diagonal(a, axis1=2, axis2=3)  # (m, F, k)
        scale = jnp.sum(diag, axis=-1, keepdims=True) / jnp.maximum(g.nbm.sum(1), 1)[:, None, None]
        eye = jnp.eye(k)[None, None]
        # Padded columns get a unit diagonal so the system stays regular; their
        # coefficient is then exactly 0 (zero right-hand side).
        pad_diag = jnp.where(g.nbm, 0.0, 1.0)[:, None, :]
        reg = ridge * scale + 1e-12
        coef = lu_solve_batched(a + eye * (reg + pad_diag)[..., None], b[..., None])[..., 0]
        icpt = mean[..., k] - jnp.sum(coef * mean[..., :k], axis=-1)  # shifted units
        return coef, icpt, s0[:, 0]

    def solve_all(sums):
        return [solve(g, *s) for g, s in zip(groups, sums)]

    def as_fits(solved):  # the layout `moments` reweights with: (F*m, k) and (F*m, 1)
        return [(jnp.transpose(cf, (1, 0, 2)).reshape(-1, cf.shape[-1]), ic.T.reshape(-1, 1)) for cf, ic, _ in solved]

    solved = solve_all(moments(None))
    if robust and int(iterations) > 0:  # one compiled reweighting pass, run `iterations` times
        solved = jax.lax.fori_loop(0, int(iterations), lambda _, sv: solve_all(moments(as_fits(sv))), solved)

    # Back to the full (n, 1 + W) regressor layout, then to the original units.
    kf = width + off
    coef = jnp.zeros((n, f, kf))
    icpt = jnp.zeros((n, f))
    cnt = jnp.zeros((n,))
    for g, (cf, ic, s0) in zip(groups, solved):
        coef = coef.at[g.rows, :, :cf.shape[-1]].set(cf)
        icpt = icpt.at[g.rows].set(ic)
        cnt = cnt.at[g.rows].set(s0)
    if self_loop:
        nb = jnp.concatenate([jnp.arange(n, dtype=jnp.int32)[:, None], pred], axis=1)
        nbm = jnp.concatenate([jnp.ones((n, 1), bool), pmask], axis=1)
    else:
        nb, nbm = pred, pmask
    # A segment with fewer observed transitions than coefficients (regressors + intercept) has no
    # unique fit (any exact fit of its few points is one, and some explode when rolled out): it holds
    # its value instead (CONST: self term 1, the rest 0), or predicts 0 without a self term.
    seen = cnt >= nbm.sum(1) + 1
    coef = jnp.where(seen[:, None, None], coef, 0.0)
    # y = coef . (z - zshift) + icpt + yshift.
    zshift = jnp.where(nbm[:, :, None], shift[nb], 0.0)  # (n, k, F)
    intercept = icpt + shift - jnp.einsum("nfk,nkf->nf", coef, zshift)
    intercept = jnp.where(seen[:, None], intercept, 0.0)
    if self_loop:
        coef = coef.at[:, :, 0].set(jnp.where(seen[:, None], coef[:, :, 0], 1.0))
    coef = jnp.transpose(coef, (0, 2, 1))  # (n, k, F)
    self_weight = coef[:, 0, :] if self_loop else jnp.zeros((n, f))
    weight = jnp.where(pmask[:, :, None], coef[:, off:, :], 0.0)
    return PropagationParams(
        neighbours=pred,
        weight=weight.astype(jnp.float32),
        self_weight=self_weight.astype(jnp.float32),
        intercept=intercept.astype(jnp.float32),
        n_obs=jnp.round(cnt).astype(jnp.int32),
    )


def arc_weights(params: PropagationParams, graph: RoadGraph) -> jnp.ndarray:
    """``(n_arcs, F) float32`` coefficient of each arc ``senders[k] -> receivers[k]``.

    Arcs missing from the table (duplicates beyond ``width``) get 0.
    """
    rows = params.neighbours[graph.receivers]  # (n_arcs, W)
    w = params.weight[graph.receivers]  # (n_arcs, W, F)
    hit = rows == graph.senders[:, None]
    slot = jnp.argmax(hit, axis=1)
    found = hit.any(axis=1)
    return jnp.where(found[:, None], jnp.take_along_axis(w, slot[:, None, None], axis=1)[:, 0, :], 0.0)


def _step(params: PropagationParams, graph: RoadGraph, x: jnp.ndarray) -> jnp.ndarray:
    """One step on ``(n, F, *batch)``."""
    extra = (None,) * (x.ndim - 2)
    wgt = params.weight[(slice(None), slice(None), slice(None)) + extra]  # (n, W, F, 1...)
    # One row gather per table column from a 2-D view: measured ~5x faster on
    # CPU than one (n, W, ...) gather, and 40x faster than gathering a 3-D operand.
    n, width = params.neighbours.shape
    flat = x.reshape(n, -1)
    flow = jnp.zeros_like(x)
    for j in range(width):
        flow = flow + wgt[:, j] * flat[params.neighbours[:, j]].reshape(x.shape)
    sw = params.self_weight[(slice(None), slice(None)) + extra]
    c = params.intercept[(slice(None), slice(None)) + extra]
    return sw * x + flow + c


def _check_sizes(params: PropagationParams, graph: RoadGraph, n_state: int, what: str) -> None:
    """Static check: parameters, graph and state all have ``graph.n_segments`` segments."""
    n = graph.n_segments
    if params.intercept.shape[0] != n or params.neighbours.shape[0] != n:
        raise ValueError(f"params are for {params.intercept.shape[0]} segments, graph has {n}")
    if n_state != n:
        raise ValueError(f"{what} has {n_state} segments on its first axis, graph has {n}")


def _with_features(params: PropagationParams, x: jnp.ndarray) -> tuple[jnp.ndarray, bool]:
    f = params.intercept.shape[1]
    if x.ndim == 1:
        if f != 1:
            raise ValueError(f"state of shape {x.shape} needs a feature axis: params have F={f}")
        return x[:, None], True
    if x.ndim != 2 or x.shape[1] != f:
        raise ValueError(f"state of shape {x.shape} is not (n,) or (n, F) with the params' F={f}")
    return x, False


def predict(params: PropagationParams, graph: RoadGraph, x: jnp.ndarray) -> jnp.ndarray:
    """One-step forecast ``X_{t+1}`` from ``X_t``.

    Args:
      params: fitted :class:`PropagationParams`.
      graph: the graph they were fitted on.
      x: ``(n,)`` (if ``F == 1``) or ``(n, F)`` float32.

    Returns:
      Same shape as ``x``.
    """
    x2, squeeze = _with_features(params, jnp.asarray(x, jnp.float32))
    _check_sizes(params, graph, x2.shape[0], "x")
    y = _step(params, graph, x2)
    return y[:, 0] if squeeze else y


def _iterate(step, x0: jnp.ndarray, horizon: int) -> jnp.ndarray:
    """``(H, *x0.shape)``: ``step`` applied ``horizon`` times, each result kept.

    Each step reads its input from, and writes its result into, one
    preallocated ``(H, ...)`` buffer (``fori_loop`` over dynamic slices), so
    XLA fuses the step into an in-place update: measured 1.6-1.8x faster on
    CPU than ``lax.scan``'s stacked outputs, which write every state twice.
    """
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    out = jnp.zeros((horizon,) + x0.shape, x0.dtype)
    out = jax.lax.dynamic_update_index_in_dim(out, step(x0), 0, 0)

    def body(t, buf):
        x = jax.lax.dynamic_index_in_dim(buf, t - 1, keepdims=False)
        return jax.lax.dynamic_update_index_in_dim(buf, step(x), t, 0)

    return jax.lax.fori_loop(1, horizon, body, out)


def rollout(params: PropagationParams, graph: RoadGraph, x0: jnp.ndarray, horizon: int) -> jnp.ndarray:
    """``horizon``-step forecast by feeding predictions back (one in-place loop).

    ``horizon`` is static: under ``jit`` use ``static_argnames="horizon"``.
    ``vmap`` over ``x0`` for many start states (or use :func:`rollout_many`).

    Args:
      params: fitted parameters.
      graph: the road graph.
      x0: ``(n,)`` or ``(n, F)`` float32 state at time ``t``.
      horizon: number of steps ``H`` (the paper uses 100).

    Returns:
      ``(H, n)`` or ``(H, n, F)`` float32: predictions for ``t+1 .. t+H``.
    """
    x2, squeeze = _with_features(params, jnp.asarray(x0, jnp.float32))
    _check_sizes(params, graph, x2.shape[0], "x0")
    ys = _iterate(lambda x: _step(params, graph, x), x2, int(horizon))
    return ys[..., 0] if squeeze else ys


_BROADCAST_BATCH = 24  # batch sizes from which rollout_many broadcasts its coefficients (measured, see there)


def rollout_many(params: PropagationParams, graph: RoadGraph, x0: jnp.ndarray, horizon: int) -> jnp.ndarray:
    """Batched :func:`rollout` with the batch on the **trailing** axis (in and out).

    Same numbers as ``jax.vmap(rollout, (None, None, 0, None))`` up to the
    axis order, but the state is kept as a 2-D ``(n, F*B)`` array so every
    per-step gather moves contiguous rows: measured ~3x faster than ``vmap``
    and than transposing to a leading batch axis at 64 seeds on CPU.

    Args:
      params, graph, horizon: as in :func:`rollout` (``horizon`` static).
      x0: ``(n, B)`` (if ``F == 1``) or ``(n, F, B)`` float32 start states.

    Returns:
      ``(H, n, B)`` or ``(H, n, F, B)`` float32 predictions for ``t+1 .. t+H``.
    """
    x0 = jnp.asarray(x0, jnp.float32)
    f = params.intercept.shape[1]
    squeeze = x0.ndim == 2
    if squeeze and f != 1:
        raise ValueError(f"states of shape {x0.shape} need a feature axis (n, F, B): params have F={f}")
    xb = x0[:, None, :] if squeeze else x0  # (n, F, B)
    if xb.ndim != 3 or xb.shape[1] != f:
        raise ValueError(f"states of shape {x0.shape} are not (n, B) or (n, F, B) with the params' F={f}")
    _check_sizes(params, graph, xb.shape[0], "x0")
    n, _, b = xb.shape
    xt = xb.reshape(n, f * b)  # features major
    nb = params.neighbours
    if b >= _BROADCAST_BATCH:
        # Coefficients (n, W, F, 1) broadcast along the batch inside the step: each step reads
        # them once instead of B copies. Measured on the 2-core CPU (Colorado, 100 steps): 1.4x
        # faster at B = 64, 1.3-1.8x at 24-760, the same bits; slower at B = 16 and not
        # bit-identical at B = 4 / 8, which keep the coefficients repeated B times (n, W, F*B).
        shape = (n, f, b)
        wgt, sw, c = params.weight[..., None], params.self_weight[..., None], params.intercept[..., None]
    else:
        shape = (n, f * b)
        wgt, sw, c = (jnp.repeat(a, b, axis=a.ndim - 1) for a in (params.weight, params.self_weight, params.intercept))

    def step(x):
        y = sw * x.reshape(shape) + c
        for j in range(nb.shape[1]):
            y = y + wgt[:, j] * x.at[nb[:, j]].get(mode="promise_in_bounds").reshape(shape)
        return y.reshape(n, f * b)

    ys = _iterate(step, xt, int(horizon))  # (H, n, F*B)
    return ys.reshape(ys.shape[0], n, b) if squeeze else ys.reshape(ys.shape[0], n, f, b)


def save(path: str | Path, params: PropagationParams) -> None:
    """Writes parameters to an ``.npz`` file (host; not jittable)."""
    atomic_write(path, lambda tmp: np.savez(tmp, **{k: np.asarray(v) for k, v in params._asdict().items()}), suffix=".npz")


def load(path: str | Path, graph: RoadGraph | None = None) -> PropagationParams:
    """Reads parameters written by :func:`save`.

    Args:
      path: the ``.npz`` file.
      graph: if given, shapes are checked against it.

    Raises:
      ValueError: missing arrays, coefficients that are not finite, or shapes that do not match ``graph``.
    """
    try:
        with np.load(Path(path), allow_pickle=False) as data:
            arrays = {k: np.asarray(data[k]) for k in data.files}
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except (OSError, EOFError, ValueError):  # zip, pickle and format errors alike
        raise ValueError(f"{path}: not a propagation parameter file (.npz from `mtjax forecast fit`)") from None
    missing = [k for k in PropagationParams._fields if k not in arrays]
    if missing:
        raise ValueError(f"{path}: not a propagation parameter file (missing {missing})")
    bad = [k for k in ("weight", "self_weight", "intercept")
           if not (np.issubdtype(arrays[k].dtype, np.number) and np.isfinite(arrays[k]).all())]
    if bad:  # a NaN coefficient would make every forecast NaN, silently
        raise ValueError(f"{path}: not finite (NaN, inf or not numbers) in {', '.join(bad)}")
    params = PropagationParams(**{k: jnp.asarray(arrays[k]) for k in PropagationParams._fields})
    if graph is not None:
        if params.intercept.shape[0] != graph.n_segments or params.neighbours.shape[0] != graph.n_segments:
            raise ValueError(
                f"{path}: parameters for {params.intercept.shape[0]} segments, graph has {graph.n_segments}"
            )
        n = graph.n_segments
        nb = np.asarray(params.neighbours, np.int64)
        row = np.arange(n)[:, None]
        arcs = np.asarray(graph.senders, np.int64) * n + np.asarray(graph.receivers, np.int64)
        in_range = (nb >= 0) & (nb < n)
        ok = in_range & ((nb == row) | np.isin(np.where(in_range, nb, 0) * n + row, arcs))
        if not ok.all():
            raise ValueError(f"{path}: parameters were fitted on another network (a coefficient names a "
                             f"predecessor that is not one here)")
    return params
