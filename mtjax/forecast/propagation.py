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
The per-segment moment sums of ``[regressors, target]`` are accumulated in one
pass over row chunks, in a ``(F*n, rows)`` layout (row gathers from a 2-D
view, sums along the contiguous axis), around a fixed per-segment shift that
keeps float32 accurate; the exact weighted centring follows, so the
intercept is unpenalised. One batched ``solve``; a ridge term
``ridge * mean(diag)`` keeps rank-deficient segments (constant or duplicated
predecessors) solvable and tends to the minimum-norm least-squares solution
as ``ridge -> 0``.

Predict gathers over the padded predecessor table (no dense adjacency). The
rollout is a ``lax.scan``; :func:`rollout_many` keeps the batch on the
trailing axis (in and out), which measured faster than ``vmap`` over
:func:`rollout` on CPU.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mtjax.files import atomic_write
from mtjax.graph import RoadGraph, max_degree, padded_neighbours

__all__ = ["PropagationParams", "fit", "predict", "rollout", "rollout_many", "arc_weights", "save", "load"]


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
      n_obs: ``(n_segments,) int32`` transitions used in the fit (0: the
        segment has no data and predicts 0).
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
    huber: float | None = None,
    iterations: int = 6,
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
        all observed.
      self_loop: static; include the self term ``a_e X_t[e]``.
      ridge: relative ridge ``ridge * mean(diag(Gram))`` (static float).
      width: static predecessor-table width (default: largest in-degree;
        required under ``jit`` with a traced graph).
      chunk: static number of time steps per accumulation chunk.
      observed_inputs: static; if False only the target ``X_{t+1}[e]`` has to
        be observed and the regressors are taken as given (e.g. a series whose
        gaps were filled, which is what the model is fed when forecasting).
      huber: static Huber threshold (in units of the series) or ``None`` for
        plain least squares. Huber is fitted by iteratively reweighted least
        squares (row weight ``min(1, huber / |residual|)``), starting from the
        least-squares fit: robust to the jumps of a crowdsensed estimate and
        closer to the median, which is what MAE scores.
      iterations: static number of reweighting passes when ``huber`` is set.

    Returns:
      :class:`PropagationParams`.
    """
    x = _as_runs(series)
    r, t, n, f = x.shape
    if n != graph.n_segments:
        raise ValueError(f"series has {n} segments, graph has {graph.n_segments}")
    m = jnp.ones((r, t, n), bool) if mask is None else jnp.broadcast_to(jnp.asarray(mask, bool), (r, t, n))
    w = max_degree(graph) if width is None else int(width)
    pred, pmask, _ = padded_neighbours(graph, width=w)
    if self_loop:
        nb = jnp.concatenate([jnp.arange(n, dtype=jnp.int32)[:, None], pred], axis=1)
        nbm = jnp.concatenate([jnp.ones((n, 1), bool), pmask], axis=1)
    else:
        nb, nbm = pred, pmask
    k = nb.shape[1]

    # A fixed per-segment shift (the unweighted mean) keeps the one-pass float32
    # moment sums accurate; the exact weighted centring is applied afterwards,
    # which leaves the intercept unpenalised.
    shift = jnp.mean(x, axis=(0, 1))  # (n, F)
    # Layout (F*n, rows): a segment's rows are contiguous, so each regressor
    # column is a gather of whole rows from a 2-D view (the fast path on CPU,
    # as in the rollout) and every sum runs along the contiguous axis.
    x = x - shift[None, None]
    xin = jnp.transpose(x[:, :-1], (3, 2, 0, 1)).reshape(f * n, -1)  # (F*n, rows)
    yout = jnp.transpose(x[:, 1:], (3, 2, 0, 1)).reshape(f * n, -1)
    min_ = jnp.transpose(m[:, :-1], (2, 0, 1)).reshape(n, -1)  # (n, rows)
    mout = jnp.transpose(m[:, 1:], (2, 0, 1)).reshape(n, -1)
    rows = xin.shape[1]
    c = max(1, min(chunk * 8, rows))  # rows per chunk (wider chunks: the work per row is small)
    n_chunks = -(-rows // c)
    pad = n_chunks * c - rows

    def chunked(a):
        a = jnp.pad(a, [(0, 0), (0, pad)])  # padding rows have weight 0
        return jnp.transpose(a.reshape(a.shape[0], n_chunks, c), (1, 0, 2))

    xin, yout, min_, mout = chunked(xin), chunked(yout), chunked(min_), chunked(mout)
    zshift = jnp.where(nbm[:, :, None], shift[nb], 0.0)  # (n, k, F)
    flat_nb = (nb[None, :, :] + n * jnp.arange(f, dtype=jnp.int32)[:, None, None]).reshape(f * n, k)
    nbm_f = jnp.tile(nbm, (f, 1))  # (F*n, k)
    pairs = [(i, j) for i in range(k + 1) for j in range(i, k + 1)]  # upper triangle of [z, y]

    def columns(xc, yc, mc, oc):
        """Regressor columns ``k x (F*n, c)`` (0 where padded), the target, row weights ``(F*n, c)``."""
        cols = [jnp.where(nbm_f[:, j:j + 1], xc[flat_nb[:, j]], 0.0) for j in range(k)]
        ok = oc
        if observed_inputs:
            for j in range(k):
                ok = ok & (mc[nb[:, j]] | ~nbm[:, j:j + 1])
        return cols + [yc], jnp.tile(ok.astype(jnp.float32), (f, 1))

    def moments(coef, icpt, reweight):
        """Weighted sums ``S0 (n,F)``, ``S1 (n,F,k+1)``, ``S2 (n,F,k+1,k+1)`` of ``[z, y]``."""
        cf = None if coef is None else jnp.transpose(coef, (1, 0, 2)).reshape(f * n, k)
        ic = None if icpt is None else icpt.T.reshape(f * n, 1)

        def body(carry, data):
            u, wf = columns(*data)
            if reweight:
                res = u[k] - ic
                for j in range(k):
                    res = res - cf[:, j:j + 1] * u[j]
                wf = wf * jnp.minimum(1.0, huber / jnp.maximum(jnp.abs(res), 1e-12))
            s0, s1, s2 = carry
            wu = [wf * a for a in u]
            # One fused multiply-reduce per column pair, along the contiguous axis.
            s1 = s1 + jnp.stack([a.sum(1) for a in wu])
            s2 = s2 + jnp.stack([jnp.sum(wu[i] * u[j], axis=1) for i, j in pairs])
            return (s0 + wf.sum(1), s1, s2), None

        init = (jnp.zeros((f * n,)), jnp.zeros((k + 1, f * n)), jnp.zeros((len(pairs), f * n)))
        (s0, s1, s2), _ = jax.lax.scan(body, init, (xin, yout, min_, mout))
        full = [[None] * (k + 1) for _ in range(k + 1)]
        for p, (i, j) in enumerate(pairs):
            full[i][j] = full[j][i] = s2[p]
        s2 = jnp.stack([jnp.stack(row) for row in full]).reshape(k + 1, k + 1, f, n)
        s1 = s1.reshape(k + 1, f, n)
        return s0.reshape(f, n).T, jnp.transpose(s1, (2, 1, 0)), jnp.transpose(s2, (3, 2, 0, 1))

    def solve(s0, s1, s2):
        safe = jnp.maximum(s0, 1e-12)
        mean = s1 / safe[..., None]  # (n, F, k+1)
        cov = s2 - s1[..., :, None] * mean[..., None, :]
        a, b = cov[..., :k, :k], cov[..., :k, k]
        diag = jnp.diagonal(a, axis1=2, axis2=3)  # (n, F, k)
        scale = jnp.sum(diag, axis=-1, keepdims=True) / jnp.maximum(nbm.sum(1), 1)[:, None, None]
        eye = jnp.eye(k)[None, None]
        # Padded columns get a unit diagonal so the system stays regular; their
        # coefficient is then exactly 0 (zero right-hand side).
        pad_diag = jnp.where(nbm, 0.0, 1.0)[:, None, :]
        reg = ridge * scale + 1e-12
        coef = jnp.linalg.solve(a + eye * (reg + pad_diag)[..., None], b[..., None])[..., 0]  # (n, F, k)
        icpt = mean[..., k] - jnp.sum(coef * mean[..., :k], axis=-1)  # shifted units
        return coef, icpt

    s0, s1, s2 = moments(None, None, False)
    cnt = s0[:, 0]
    coef, icpt = solve(s0, s1, s2)
    if huber is not None:
        for _ in range(int(iterations)):
            coef, icpt = solve(*moments(coef, icpt, True))
    seen = cnt > 0
    coef = jnp.where(seen[:, None, None], coef, 0.0)
    # Back to the original units: y = coef . (z - zshift) + icpt + yshift.
    intercept = icpt + shift - jnp.einsum("nfk,nkf->nf", coef, zshift)
    intercept = jnp.where(seen[:, None], intercept, 0.0)
    coef = jnp.transpose(coef, (0, 2, 1))  # (n, k, F)
    off = 1 if self_loop else 0
    self_weight = coef[:, 0, :] if self_loop else jnp.zeros((n, f))
    weight = jnp.where(pmask[:, :, None], coef[:, off:, :], 0.0)
    return PropagationParams(
        neighbours=pred,
        weight=weight.astype(jnp.float32),
        self_weight=self_weight.astype(jnp.float32),
        intercept=intercept.astype(jnp.float32),
        n_obs=cnt.astype(jnp.int32),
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


def _with_features(params: PropagationParams, x: jnp.ndarray) -> tuple[jnp.ndarray, bool]:
    f = params.intercept.shape[1]
    if x.ndim == 1:
        if f != 1:
            raise ValueError(f"state of shape {x.shape} needs a feature axis: params have F={f}")
        return x[:, None], True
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
    y = _step(params, graph, x2)
    return y[:, 0] if squeeze else y


def rollout(params: PropagationParams, graph: RoadGraph, x0: jnp.ndarray, horizon: int) -> jnp.ndarray:
    """``horizon``-step forecast by feeding predictions back (``lax.scan``).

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

    def body(x, _):
        y = _step(params, graph, x)
        return y, y

    _, ys = jax.lax.scan(body, x2, None, length=int(horizon))
    return ys[..., 0] if squeeze else ys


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
    n, _, b = xb.shape
    xt = xb.reshape(n, f * b)  # features major
    wgt = jnp.repeat(params.weight, b, axis=2)  # (n, W, F*B), broadcast once outside the scan
    sw = jnp.repeat(params.self_weight, b, axis=1)
    c = jnp.repeat(params.intercept, b, axis=1)
    nb = params.neighbours

    def body(x, _):
        y = sw * x + c
        for j in range(nb.shape[1]):
            y = y + wgt[:, j] * x[nb[:, j]]
        return y, y

    _, ys = jax.lax.scan(body, xt, None, length=int(horizon))  # (H, n, F*B)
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
      ValueError: missing arrays or shapes that do not match ``graph``.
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
