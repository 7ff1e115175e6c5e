"""Context propagation: the propagation model over a junction neighbourhood, with self lags and the network mean.

For every segment ``e``::

    X_{t+1}[e] = a_e X_t[e] + sum_j w_ej X_t[N_e[j]] + sum_l b_el X_{t-l}[e] + g_e mean(X_t) + c_e

``N_e`` is a padded neighbour table (by default
:func:`mtjax.graph.junction_neighbourhood`: predecessors, successors and the
segments that feed the same successors), ``l`` runs over static lags
(steps back, e.g. ``(20,)``) and ``mean(X_t)`` is the mean over all
segments: the network's demand level, which no local term sees. It is the
paper's propagation model (:mod:`mtjax.forecast.propagation`, predecessors
and a self term) with a wider neighbourhood and a longer input window; on the
Colorado Springs vehicle counts these three additions are what closes the gap
to a dense VAR(1) at 50 and 100 steps (docs/forecasting.md).

Fit: one least-squares problem per segment over the training transitions
(optionally only those whose target is observed), ridge ``ridge *
mean(diag)`` on every column but the intercept. Segments are grouped by
neighbour count so each group's normal equations are only as wide as they
need; the moment matrices are accumulated over blocks of transitions in one
jitted call (each block transposed in cache, so the normal equations are one
batched product along the contiguous axis), around a per-segment shift that
keeps float32 accurate.

Rollout: pure ``jit`` / ``vmap`` kernels that start from the last
``H >= max(lags) + 1`` states and write into one time-major buffer.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mtjax.forecast.linsolve import huber_threshold, lu_solve_batched

__all__ = ["ContextParams", "fit", "predict", "rollout", "rollout_many", "context_steps"]


class ContextParams(NamedTuple):
    """Fitted context-propagation parameters (``n`` segments, ``W`` neighbour slots, ``L`` lags).

    Attributes:
      neighbours: ``(n, W) int32`` neighbour table (the segment itself where padded).
      neighbour_weight: ``(n, W) float32`` ``w_ej`` (0 where padded).
      self_weight: ``(n,) float32`` ``a_e``.
      lags: ``(L,) int32`` steps back of the lag terms, each >= 1.
      lag_weight: ``(n, L) float32`` ``b_el``.
      mean_weight: ``(n,) float32`` ``g_e`` (0 when the mean term is off).
      intercept: ``(n,) float32`` ``c_e``.
      n_obs: ``(n,) int32`` training transitions used per segment. A segment
        with fewer than its coefficient count holds its value (self weight 1,
        the rest 0).
    """

    neighbours: jnp.ndarray
    neighbour_weight: jnp.ndarray
    self_weight: jnp.ndarray
    lags: jnp.ndarray
    lag_weight: jnp.ndarray
    mean_weight: jnp.ndarray
    intercept: jnp.ndarray
    n_obs: jnp.ndarray


def context_steps(lags: tuple[int, ...]) -> int:
    """History steps a rollout needs: ``max(lags) + 1`` (1 without lags)."""
    return max((int(v) for v in lags), default=0) + 1


def _groups(counts: np.ndarray) -> list[tuple[np.ndarray, int]]:
    """Segments split by neighbour count into at most 3 groups ``(rows, width)``, widths 2 / 4 / max."""
    wmax = int(counts.max()) if counts.size else 0
    edges = sorted({min(2, wmax), min(4, wmax), wmax})
    out, lo = [], -1
    for hi in edges:
        rows = np.nonzero((counts > lo) & (counts <= hi))[0]
        if rows.size:
            out.append((rows.astype(np.int32), int(hi)))
        lo = hi
    return out


def fit(
    series: np.ndarray | jnp.ndarray,
    neighbours: np.ndarray,
    neighbour_mask: np.ndarray,
    mask: np.ndarray | jnp.ndarray | None = None,
    *,
    lags: tuple[int, ...] = (20,),
    use_mean: bool = True,
    ridge: float = 1e-5,
    chunk: int = 256,
    huber: float | None = None,
    iterations: int = 3,
) -> ContextParams:
    """Least-squares fit of the context model, one problem per segment.

    Host-level (the groups come from the concrete neighbour table); the moment
    accumulation and solves run as one jitted call.

    Args:
      series: ``(R, T, n)`` or ``(T, n)`` float32, finite (fill gaps first).
        Runs are separate simulations: no transition or lag crosses a run.
      neighbours, neighbour_mask: ``(n, W)`` host table, valid entries first
        in each row (as :func:`mtjax.graph.junction_neighbourhood` gives).
      mask: same shape as ``series``, bool: a transition ``t -> t+1`` of
        segment ``e`` counts only where ``X_{t+1}[e]`` is observed. ``None``: all.
      lags: static steps back (each >= 1).
      use_mean: include the network-mean term.
      ridge: relative ridge on every coefficient but the intercept.
      chunk: transitions per accumulation block (64-512 measured within 10 % on
        Colorado Springs, 256 the fastest).
      huber: Huber threshold (units of the series) or ``None`` for least
        squares; fitted by ``iterations`` reweighting passes (row weight
        ``min(1, huber / |residual|)``) from the least-squares fit.
      iterations: reweighting passes when ``huber`` is set.

    Raises:
      ValueError: on shapes that do not match, non-finite data, a lag < 1, a
        Huber threshold that is not positive, or
        runs too short for the largest lag.
    """
    x, m, nb, nbm, groups, lag_t = _checked(series, neighbours, neighbour_mask, mask, lags)
    # The threshold is an argument, not a static: taken from the data's spread, it would compile per dataset.
    return _fit_compiled(x, m, nb, nbm, huber_threshold(huber), groups=groups, lags=lag_t,
                         use_mean=bool(use_mean), ridge=float(ridge), chunk=int(chunk), robust=huber is not None,
                         iterations=int(iterations))


def _checked(series, neighbours, neighbour_mask, mask, lags):
    """Validated ``(x (R, T, n), mask or None, nb, nbm, static groups, sorted lags)`` for :func:`_fit_compiled`."""
    if not np.isfinite(np.asarray(series)).all():  # on the host: an eager jnp check compiles per shape
        raise ValueError("series holds NaN or inf: fill gaps first (e.g. dataset.fill_forward)")
    x = jnp.asarray(series, jnp.float32)
    if x.ndim == 2:
        x = x[None]
    if x.ndim != 3:
        raise ValueError(f"series must be (R, T, n) or (T, n), got shape {tuple(np.shape(series))}")
    r, t, n = x.shape
    nb = np.asarray(neighbours, np.int32)
    nbm = np.asarray(neighbour_mask, bool)
    if nb.shape != nbm.shape or nb.ndim != 2 or nb.shape[0] != n:
        raise ValueError(f"neighbour table {nb.shape} / mask {nbm.shape} do not fit {n} segments")
    counts = nbm.sum(1)
    if np.any(nbm[:, 1:] & ~nbm[:, :-1]):
        raise ValueError("neighbour_mask must list each segment's valid neighbours first")
    lag_t = tuple(sorted({int(v) for v in lags}))
    if any(v < 1 for v in lag_t):
        raise ValueError(f"lags must be >= 1 step, got {tuple(lags)}")
    need = context_steps(lag_t) + 1
    if t < need:
        raise ValueError(f"runs of {t} steps are too short for lags {lag_t} (need {need})")
    m = None if mask is None else jnp.broadcast_to(jnp.asarray(mask, bool), x.shape)
    groups = tuple((tuple(int(i) for i in rows), w) for rows, w in _groups(counts))
    return x, m, jnp.asarray(nb), jnp.asarray(nbm), groups, lag_t


@functools.partial(jax.jit, static_argnames=("groups", "lags", "use_mean", "ridge", "chunk", "robust", "iterations"))
def _fit_compiled(x, mask, nb, nbm, huber, *, groups, lags, use_mean, ridge, chunk, robust,
                  iterations) -> ContextParams:
    """:func:`fit` on checked inputs: ``x (R, T, n)``, ``mask (R, T, n)`` or ``None``, ``huber ()`` (read
    only when ``robust``)."""
    r, t, n = x.shape
    lmax = max(lags, default=0)
    n_lags = len(lags)
    rows_total = r * t
    flat = x.reshape(rows_total, n)
    shift = jnp.mean(flat, axis=0)  # (n,) per-segment shift, float32 accuracy of the moment sums
    data = jnp.concatenate([jnp.zeros((lmax, n)), flat - shift[None]], axis=0)  # row i + lmax = row i
    seen = None if mask is None else jnp.concatenate([jnp.zeros((lmax, n), bool), mask.reshape(rows_total, n)])
    pos = jnp.arange(rows_total) % t
    usable = (pos >= lmax) & (pos < t - 1)  # transition i -> i+1 inside one run, with its lags
    c = max(1, min(int(chunk), rows_total - 1))
    n_blocks = -(-(rows_total - 1) // c)

    gdefs = []
    for rows, w in groups:
        rows_a = jnp.asarray(rows, jnp.int32)
        gdefs.append((rows_a, nb[rows_a, :w], nbm[rows_a, :w], w))
    n_extra = n_lags + (1 if use_mean else 0)

    def design(block_t, gi):
        """``(m, K, c)`` regressors ``[self, neighbours, lags, mean, 1]`` and ``(m, c)`` targets.

        ``block_t`` is the block transposed to ``(n, lmax + c + 1)``: every column below is
        a row gather, and the moments contract along the contiguous axis.
        """
        rows_a, gnb, gnbm, w = gdefs[gi]
        xt = block_t[:, lmax:lmax + c]
        m = rows_a.shape[0]
        cols = [xt[rows_a][:, None], jnp.where(gnbm[..., None], xt[gnb], 0.0)]
        cols += [block_t[rows_a, lmax - lag:lmax - lag + c][:, None] for lag in lags]
        if use_mean:
            cols.append(jnp.broadcast_to(xt.mean(0)[None, None], (m, 1, c)))
        cols.append(jnp.ones((m, 1, c)))
        return jnp.concatenate(cols, 1), block_t[rows_a, lmax + 1:lmax + 1 + c]

    def accumulate(coefs):
        """Per group ``gram (m, K, K)`` and ``rhs (m, K)``; Huber row weights around ``coefs`` if given.

        One batched product per block. One multiply-reduce per column pair instead ran 1.7x
        faster warm on Colorado Springs' count, but compiled 2-3x as many XLA:CPU kernels
        (each its own memory mappings: the test suite ran out of them) and took 1.5-3x as long
        to compile.
        """

        def body(i, carry):
            st = jnp.minimum(i * c, rows_total - 1 - c)
            block_t = jax.lax.dynamic_slice_in_dim(data, st, c + lmax + 1).T
            ok = jax.lax.dynamic_slice_in_dim(usable, st, c) & (st + jnp.arange(c) >= i * c)
            if seen is not None:
                seen_next = jax.lax.dynamic_slice_in_dim(seen, st + lmax + 1, c).T  # (n, c)
            out = []
            for gi, (gram, rhs) in enumerate(carry):
                z, y = design(block_t, gi)
                wgt = ok[None, :].astype(jnp.float32)
                if seen is not None:
                    wgt = wgt * seen_next[gdefs[gi][0]]
                else:
                    wgt = jnp.broadcast_to(wgt, y.shape)
                if coefs is not None:
                    res = y - jnp.einsum("mk,mkc->mc", coefs[gi], z)
                    wgt = wgt * jnp.minimum(1.0, huber / jnp.maximum(jnp.abs(res), 1e-12))
                zw = z * wgt[:, None, :]
                out.append((gram + jnp.einsum("mic,mjc->mij", zw, z), rhs + jnp.einsum("mic,mc->mi", zw, y)))
            return tuple(out)

        init = tuple((jnp.zeros((g[0].shape[0], g[3] + n_extra + 2, g[3] + n_extra + 2)),
                      jnp.zeros((g[0].shape[0], g[3] + n_extra + 2))) for g in gdefs)
        return jax.lax.fori_loop(0, n_blocks, body, init)

    def valid_columns(gi):
        rows_a, _, gnbm, _ = gdefs[gi]
        return jnp.concatenate([jnp.ones((rows_a.shape[0], 1), bool), gnbm,
                                jnp.ones((rows_a.shape[0], n_extra + 1), bool)], axis=1)  # (m, K)

    def solve(sums):
        """Per group ``(m, K)`` coefficients (0 on padded columns and where data is too scarce)."""
        out = []
        for gi, (gram, rhs) in enumerate(sums):
            k = gram.shape[-1]
            valid_col = valid_columns(gi)
            diag = jnp.diagonal(gram, axis1=1, axis2=2)
            scale = (jnp.sum(jnp.where(valid_col[:, :-1], diag[:, :-1], 0.0), 1)
                     / jnp.maximum(valid_col[:, :-1].sum(1), 1))
            pen = jnp.where(valid_col, ridge * scale[:, None] + 1e-12, 1.0)  # padded columns: unit diagonal, coef 0
            pen = pen.at[:, -1].set(1e-12)  # the intercept is not penalised
            coef = lu_solve_batched(gram + pen[..., None] * jnp.eye(k)[None], rhs[..., None])[..., 0]
            out.append(jnp.where(valid_col, coef, 0.0))
        return out

    sums = accumulate(None)
    coefs = solve(sums)
    if robust and iterations > 0:  # iteratively reweighted least squares, from the LS fit
        coefs = jax.lax.fori_loop(0, int(iterations), lambda _, cf: solve(accumulate(cf)), coefs)
    counts = [gram[:, -1, -1] for gram, _ in sums]  # unweighted transitions per segment
    return _assemble(coefs, counts, shift, nb, nbm, gdefs, [valid_columns(gi) for gi in range(len(gdefs))], lags,
                     use_mean)


def _assemble(coefs, counts, shift, nb, nbm, gdefs, valid_cols, lags, use_mean) -> ContextParams:
    """Group coefficients (shifted units) -> :class:`ContextParams` in raw units."""
    n = shift.shape[0]
    n_lags = len(lags)
    width = nb.shape[1]
    self_w = jnp.ones((n,))
    nb_w = jnp.zeros((n, width))
    lag_w = jnp.zeros((n, n_lags))
    mean_w = jnp.zeros((n,))
    icpt = jnp.zeros((n,))
    cnt = jnp.zeros((n,))
    for gi, ((rows_a, _, _, w), coef, n_seen) in enumerate(zip(gdefs, coefs, counts)):
        ok = n_seen >= valid_cols[gi].sum(1)  # enough transitions for a unique fit, else hold the value
        coef = jnp.where(ok[:, None], coef, 0.0)
        self_w = self_w.at[rows_a].set(jnp.where(ok, coef[:, 0], 1.0))
        nb_w = nb_w.at[rows_a, :w].set(coef[:, 1:1 + w])
        lag_w = lag_w.at[rows_a].set(coef[:, 1 + w:1 + w + n_lags])
        if use_mean:
            mean_w = mean_w.at[rows_a].set(coef[:, 1 + w + n_lags])
        icpt = icpt.at[rows_a].set(coef[:, -1])
        cnt = cnt.at[rows_a].set(n_seen)
    # Back to raw units: y - s_e = a (x_e - s_e) + sum w (x_j - s_j) + sum b (x_e,lag - s_e) + g (mean x - mean s) + c.
    raw_icpt = (icpt + shift - self_w * shift - jnp.sum(nb_w * shift[nb], 1) - lag_w.sum(1) * shift
                - mean_w * jnp.mean(shift))
    return ContextParams(
        neighbours=nb.astype(jnp.int32), neighbour_weight=jnp.where(nbm, nb_w, 0.0).astype(jnp.float32),
        self_weight=self_w.astype(jnp.float32), lags=jnp.asarray(lags, jnp.int32).reshape(n_lags),
        lag_weight=lag_w.astype(jnp.float32), mean_weight=mean_w.astype(jnp.float32),
        intercept=raw_icpt.astype(jnp.float32), n_obs=jnp.round(cnt).astype(jnp.int32))


def predict(params: ContextParams, history: jnp.ndarray) -> jnp.ndarray:
    """One step ``(H, n, ...) -> (n, ...)``: the next state after ``history[-1]``.

    ``history[-1 - l]`` is the state ``l`` steps back; ``H >= max(lags) + 1``
    (a lag reaching past the history reads ``history[0]``). Trailing axes are a batch.
    """
    return _next(params, history, history.shape[0] - 1)


def _next(params: ContextParams, buf: jnp.ndarray, p: jnp.ndarray | int) -> jnp.ndarray:
    """Next state from a time-major buffer ``(T, n, ...)`` whose current state is ``buf[p]``."""
    x = jax.lax.dynamic_index_in_dim(buf, p, keepdims=False)
    extra = (slice(None),) + (None,) * (x.ndim - 1)
    out = params.self_weight[extra] * x + params.intercept[extra]
    for j in range(params.neighbours.shape[1]):  # one row gather per slot: faster than (n, W, B) at once
        out = out + params.neighbour_weight[:, j][extra] * x[params.neighbours[:, j]]
    for j in range(params.lags.shape[0]):  # static count, traced steps back
        # Clamped: a history shorter than the lag reads its first step (a negative index would wrap).
        back = jax.lax.dynamic_index_in_dim(buf, jnp.maximum(p - params.lags[j], 0), keepdims=False)
        out = out + params.lag_weight[:, j][extra] * back
    return out + params.mean_weight[extra] * jnp.mean(x, axis=0, keepdims=True)


def rollout_many(params: ContextParams, history: jnp.ndarray, horizon: int) -> jnp.ndarray:
    """``(H, n, B) -> (horizon, n, B)``: ``horizon`` steps after ``history[-1]``, batch on the trailing axis.

    ``H`` (static) should be at least ``max(lags) + 1`` (:func:`context_steps`);
    with fewer, a lag reaching past the history reads its first step.
    The states are written into one preallocated ``(H + horizon, n, B)``
    buffer in place.
    """
    h = history.shape[0]
    buf = jnp.concatenate([history, jnp.zeros((int(horizon),) + history.shape[1:], history.dtype)], axis=0)

    def step(i, b):
        nxt = _next(params, b, h - 1 + i)
        return jax.lax.dynamic_update_index_in_dim(b, nxt.astype(b.dtype), h + i, axis=0)

    return jax.lax.fori_loop(0, int(horizon), step, buf)[h:]


def rollout(params: ContextParams, history: jnp.ndarray, horizon: int) -> jnp.ndarray:
    """``(H, n) -> (horizon, n)``; ``vmap`` over a leading batch axis of ``history`` for seeds."""
    return rollout_many(params, history[..., None], horizon)[..., 0]
