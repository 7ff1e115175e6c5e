"""DCRNN baseline (Li et al., ICLR 2018) in flax + optax.

Diffusion-convolutional GRU cells (DCGRU) in an encoder-decoder: the encoder
reads the ``K``-step history, the decoder emits ``decoder_steps`` forecasts,
feeding back its own output (or, while training, the ground truth with a
probability decaying by inverse-sigmoid scheduled sampling). Horizons longer
than ``decoder_steps`` run the model consecutively: the last ``K`` forecasts
become the next history.

Diffusion is bidirectional random-walk diffusion of order ``K_d`` (default
2) over the segment graph with binary arc weights: the forward walk
``D_O^-1 W`` averages the successors of a segment, the backward walk
``D_I^-1 W^T`` its predecessors, and ``X *G f = sum_k (Wf_k (D_O^-1 W)^k X +
Wb_k (D_I^-1 W^T)^k X)`` (powers as in the paper, not the Chebyshev-like
recursion of the reference code). Diffusion steps are ``jax.ops.segment_sum``
over arcs; no dense matrix appears in the model.

The loss is MAE on z-scored values at the points where the target exists
(``mask``); training uses Adam with gradient clipping, early stopping on
validation MAE, seeded initialisation, sampling and window order.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from typing import Any, Callable, Mapping, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import traverse_util

from mtjax.forecast.base import check_history, load_model_file, save_model_file
from mtjax.forecast.dataset import ForecastSeries
from mtjax.graph import RoadGraph

__all__ = [
    "DcrnnConfig",
    "DiffusionSupport",
    "diffusion_support",
    "random_walk",
    "diffusion_features",
    "DCGRUCell",
    "DCRNNNet",
    "DcrnnForecaster",
    "FittedDcrnn",
    "teacher_probability",
]

NAME = "dcrnn"


@dataclasses.dataclass(frozen=True)
class DcrnnConfig:
    """DCRNN options.

    Attributes:
      history: encoder input steps ``K`` (the paper: 1).
      units: hidden units per DCGRU layer.
      layers: stacked DCGRU layers in encoder and decoder.
      diffusion_steps: random-walk order ``K_d`` per direction.
      decoder_steps: forecast steps per model call (training horizon).
      batch_size: windows per training batch.
      epochs: maximum epochs.
      batches_per_epoch: cap on batches per epoch (``None``: all windows).
      patience: epochs without validation improvement before stopping.
      learning_rate: Adam step size.
      clip_norm: global gradient-norm clip.
      ss_decay: inverse-sigmoid scheduled-sampling constant ``tau`` in
        batches: teacher probability ``tau / (tau + exp(i / tau))``.
      val_windows: validation windows scored per epoch (fixed, seeded subset).
      predict_batch: windows per prediction call (padded, so one compile).
      seed: initialisation, sampling and shuffling seed.
    """

    history: int = 1
    units: int = 32
    layers: int = 2
    diffusion_steps: int = 2
    decoder_steps: int = 10
    batch_size: int = 32
    epochs: int = 30
    batches_per_epoch: int | None = 200
    patience: int = 5
    learning_rate: float = 3e-3
    clip_norm: float = 5.0
    ss_decay: float = 2000.0
    val_windows: int = 256
    predict_batch: int = 64
    seed: int = 0


class DiffusionSupport(NamedTuple):
    """Random-walk transition weights as arc lists (duplicates merged).

    Attributes:
      senders: ``(A,) int32`` arc tails.
      receivers: ``(A,) int32`` arc heads.
      fwd_weight: ``(A,) float32`` ``1 / outdeg(senders[k])``: entry of ``D_O^-1 W``.
      bwd_weight: ``(A,) float32`` ``1 / indeg(receivers[k])``: entry of ``D_I^-1 W^T``.
    """

    senders: jnp.ndarray
    receivers: jnp.ndarray
    fwd_weight: jnp.ndarray
    bwd_weight: jnp.ndarray


def diffusion_support(graph: RoadGraph) -> DiffusionSupport:
    """Builds the support on the host (not jittable: arc deduplication depends on data)."""
    n = graph.n_segments
    s = np.asarray(graph.senders, dtype=np.int64)
    r = np.asarray(graph.receivers, dtype=np.int64)
    if s.size:
        arcs = np.unique(s * n + r)
        s, r = arcs // n, arcs % n
    outdeg = np.bincount(s, minlength=n).astype(np.float64)
    indeg = np.bincount(r, minlength=n).astype(np.float64)
    return DiffusionSupport(
        senders=jnp.asarray(s, dtype=jnp.int32),
        receivers=jnp.asarray(r, dtype=jnp.int32),
        fwd_weight=jnp.asarray(1.0 / outdeg[s] if s.size else np.zeros(0), dtype=jnp.float32),
        bwd_weight=jnp.asarray(1.0 / indeg[r] if r.size else np.zeros(0), dtype=jnp.float32),
    )


def random_walk(support: DiffusionSupport, x: jnp.ndarray, *, forward: bool) -> jnp.ndarray:
    """One random-walk step.

    Args:
      support: arc weights.
      x: ``(E, F)`` node features.
      forward: ``True``: ``(D_O^-1 W) x`` (mean over successors); ``False``:
        ``(D_I^-1 W^T) x`` (mean over predecessors). Nodes without such
        neighbours get 0.

    Returns:
      ``(E, F)``.
    """
    n = x.shape[0]
    if forward:
        msg = support.fwd_weight[:, None] * x[support.receivers]
        return jax.ops.segment_sum(msg, support.senders, num_segments=n)
    msg = support.bwd_weight[:, None] * x[support.senders]
    return jax.ops.segment_sum(msg, support.receivers, num_segments=n)


def diffusion_features(support: DiffusionSupport, x: jnp.ndarray, *, steps: int) -> jnp.ndarray:
    """Stacks ``[x, Pf x, ..., Pf^K x, Pb x, ..., Pb^K x]`` along features.

    Args:
      x: ``(E, F)``.
      steps: diffusion order ``K``.

    Returns:
      ``(E, F * (2K + 1))``.
    """
    feats = [x]
    for forward in (True, False):
        z = x
        for _ in range(steps):
            z = random_walk(support, z, forward=forward)
            feats.append(z)
    return jnp.concatenate(feats, axis=-1)


class DiffusionConv(nn.Module):
    """Diffusion convolution: a dense map of the stacked diffusion features."""

    features: int
    steps: int
    bias_init: float = 0.0

    @nn.compact
    def __call__(self, support: DiffusionSupport, x: jnp.ndarray) -> jnp.ndarray:
        z = diffusion_features(support, x, steps=self.steps)
        return nn.Dense(self.features, bias_init=nn.initializers.constant(self.bias_init))(z)


class DCGRUCell(nn.Module):
    """GRU cell with diffusion convolutions in place of matrix products.

    ``(x (E, F), h (E, U)) -> h' (E, U)``; gate bias starts at 1 as in DCRNN.
    """

    units: int
    steps: int

    @nn.compact
    def __call__(self, support: DiffusionSupport, x: jnp.ndarray, h: jnp.ndarray) -> jnp.ndarray:
        gates = nn.sigmoid(DiffusionConv(2 * self.units, self.steps, 1.0, name="gates")(
            support, jnp.concatenate([x, h], axis=-1)))
        r, u = jnp.split(gates, 2, axis=-1)
        c = nn.tanh(DiffusionConv(self.units, self.steps, name="candidate")(
            support, jnp.concatenate([x, r * h], axis=-1)))
        return u * h + (1.0 - u) * c


class DCRNNNet(nn.Module):
    """Encoder-decoder for one window (batch with ``jax.vmap``).

    Call args:
      support: diffusion support.
      history: ``(K, E)`` z-scored inputs, oldest first.
      teacher: ``(H, E)`` z-scored ground truth fed back with probability
        ``teacher_prob`` (``H = decoder_steps``; zeros at inference).
      teacher_prob: scalar in [0, 1]; 0 at inference.
      key: PRNG key for the scheduled-sampling coin flips.

    Returns:
      ``(H, E)`` z-scored forecasts.
    """

    units: int
    layers: int
    steps: int
    decoder_steps: int

    @nn.compact
    def __call__(self, support, history, teacher, teacher_prob, key):
        n = history.shape[-1]
        enc = [DCGRUCell(self.units, self.steps, name=f"encoder_{i}") for i in range(self.layers)]
        dec = [DCGRUCell(self.units, self.steps, name=f"decoder_{i}") for i in range(self.layers)]
        proj = nn.Dense(1, name="projection")
        h = [jnp.zeros((n, self.units), history.dtype) for _ in range(self.layers)]
        for t in range(history.shape[0]):
            x = history[t][:, None]
            for i, cell in enumerate(enc):
                h[i] = cell(support, x, h[i])
                x = h[i]
        x_in = jnp.zeros((n, 1), history.dtype)  # GO symbol
        keys = jax.random.split(key, self.decoder_steps)
        outs = []
        for t in range(self.decoder_steps):
            x = x_in
            for i, cell in enumerate(dec):
                h[i] = cell(support, x, h[i])
                x = h[i]
            y = proj(x)
            outs.append(y[:, 0])
            use_truth = jax.random.bernoulli(keys[t], teacher_prob)
            x_in = jnp.where(use_truth, teacher[t][:, None], jax.lax.stop_gradient(y))
        return jnp.stack(outs)


def teacher_probability(batch_index: int, decay: float) -> float:
    """Inverse-sigmoid scheduled sampling: ``tau / (tau + exp(i / tau))``."""
    return decay / (decay + math.exp(min(batch_index / decay, 700.0)))


def _make_net(cfg: DcrnnConfig) -> DCRNNNet:
    return DCRNNNet(units=cfg.units, layers=cfg.layers, steps=cfg.diffusion_steps, decoder_steps=cfg.decoder_steps)


def _make_forecast_fn(cfg: DcrnnConfig) -> Callable:
    return _forecast_fn(cfg.units, cfg.layers, cfg.diffusion_steps, cfg.decoder_steps)


@functools.lru_cache(maxsize=16)
def _forecast_fn(units: int, layers: int, steps: int, decoder_steps: int) -> Callable:
    """Jitted ``(params, support, history (B,K,E)) -> (B,H,E)``, z-scored, no teacher.

    Cached per architecture so a model and its reloaded copy share compilations.
    """
    net = DCRNNNet(units=units, layers=layers, steps=steps, decoder_steps=decoder_steps)

    def one(params, support, hist):
        h = net.decoder_steps
        teacher = jnp.zeros((h, hist.shape[-1]), hist.dtype)
        return net.apply({"params": params}, support, hist, teacher, jnp.float32(0.0), jax.random.PRNGKey(0))

    return jax.jit(jax.vmap(one, in_axes=(None, None, 0)))


@functools.lru_cache(maxsize=16)
def _train_step_fn(units: int, layers: int, steps: int, decoder_steps: int,
                   clip_norm: float) -> Callable:
    """Jitted ``step(params, opt_state, support, windows, teacher_prob, key)``.

    Cached per architecture so repeated fits (seeds, tests) reuse the compilation; the
    learning rate lives in the optimiser state (:func:`_optimizer`), so it is not a cache key.
    """
    net = DCRNNNet(units=units, layers=layers, steps=steps, decoder_steps=decoder_steps)
    tx = _optimizer(clip_norm, 0.0)

    def loss_fn(p, support, w, prob, step_key):
        keys = jax.random.split(step_key, w.history.shape[0])
        pred = jax.vmap(net.apply, in_axes=(None, None, 0, 0, None, 0))(
            {"params": p}, support, w.history, w.teacher, prob, keys)
        return jnp.sum(w.mask * jnp.abs(pred - w.target)) / jnp.maximum(jnp.sum(w.mask), 1.0)

    @jax.jit
    def step(p, s, support, w, prob, step_key):
        loss, grads = jax.value_and_grad(loss_fn)(p, support, w, prob, step_key)
        updates, s = tx.update(grads, s, p)
        return optax.apply_updates(p, updates), s, loss

    return step


def _optimizer(clip_norm: float, learning_rate: float) -> optax.GradientTransformation:
    """Adam after global-norm clipping; the step size is a state hyperparameter."""
    return optax.chain(optax.clip_by_global_norm(clip_norm),
                       optax.inject_hyperparams(optax.adam)(learning_rate=learning_rate))


@dataclasses.dataclass(frozen=True, eq=False)
class FittedDcrnn:
    """A trained DCRNN.

    Attributes:
      config: the options it was trained with.
      params: flax parameter pytree.
      support: diffusion support of the graph.
      mean, std: z-score of the target, target units.
      n_segments: ``E``.
      fit_info: epochs run, best validation MAE, ...
    """

    config: DcrnnConfig
    params: Any
    support: DiffusionSupport
    mean: float
    std: float
    n_segments: int
    fit_info: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    name: str = NAME

    def __post_init__(self) -> None:
        object.__setattr__(self, "_forecast", _make_forecast_fn(self.config))

    @property
    def info(self) -> Mapping[str, Any]:
        return self.fit_info

    def predict(self, history: np.ndarray, horizon: int) -> np.ndarray:
        """``(B, K', E)`` -> ``(B, horizon, E)``; uses the last ``K`` history steps."""
        k = self.config.history
        h = check_history(history, n_segments=self.n_segments, min_steps=k, horizon=horizon)
        hist = (h[:, -k:, :] - self.mean) / self.std
        out = np.empty((h.shape[0], horizon, self.n_segments), np.float32)
        bs = self.config.predict_batch
        for lo in range(0, hist.shape[0], bs):
            part = hist[lo:lo + bs]
            m = part.shape[0]
            if m < bs:  # pad to the fixed batch so the forecast function compiles once
                part = np.concatenate([part, np.zeros((bs - m, k, self.n_segments), np.float32)])
            done = 0
            while done < horizon:
                pred = np.asarray(self._forecast(self.params, self.support, jnp.asarray(part)))
                take = min(pred.shape[1], horizon - done)
                out[lo:lo + m, done:done + take] = pred[:m, :take]
                done += take
                part = np.concatenate([part, pred], axis=1)[:, -k:]
        return out * self.std + self.mean

    def save(self, path: str | os.PathLike) -> None:
        flat = traverse_util.flatten_dict(jax.device_get(self.params), sep="/")
        cfg = {"config": dataclasses.asdict(self.config), "mean": self.mean, "std": self.std,
               "n_segments": self.n_segments, "info": dict(self.fit_info)}
        save_model_file(path, NAME, cfg, {k: np.asarray(v) for k, v in flat.items()})


class _Windows(NamedTuple):
    history: np.ndarray  # (B, K, E) z-scored filled inputs
    teacher: np.ndarray  # (B, H, E) z-scored filled inputs after the window
    target: np.ndarray  # (B, H, E) z-scored raw targets
    mask: np.ndarray  # (B, H, E) float32 target exists


def _window_index(series: ForecastSeries, k: int, h: int) -> np.ndarray:
    r, t, _ = series.inputs.shape
    starts = np.arange(k - 1, t - h)
    return np.array([(ri, s) for ri in range(r) for s in starts], dtype=np.int64).reshape(-1, 2)


class _Scaled(NamedTuple):
    inputs: np.ndarray  # (R, T, E) z-scored filled inputs
    targets: np.ndarray  # (R, T, E) z-scored raw targets
    mask: np.ndarray  # (R, T, E) float32


def _scale(series: ForecastSeries, mean: float, std: float) -> _Scaled:
    return _Scaled(((series.inputs - mean) / std).astype(np.float32),
                   ((series.targets - mean) / std).astype(np.float32), series.mask.astype(np.float32))


def _gather(z: _Scaled, idx: np.ndarray, k: int, h: int) -> _Windows:
    run, t = idx[:, 0:1], idx[:, 1:2]
    past = t + np.arange(-k + 1, 1)
    fut = t + np.arange(1, h + 1)
    return _Windows(z.inputs[run, past], z.inputs[run, fut], z.targets[run, fut], z.mask[run, fut])


@dataclasses.dataclass(frozen=True)
class DcrnnForecaster:
    """Trains a :class:`FittedDcrnn`; ``progress`` receives one line per epoch."""

    config: DcrnnConfig = DcrnnConfig()
    progress: Callable[[str], None] | None = None
    name: str = NAME

    @property
    def history(self) -> int:
        return self.config.history

    def fit(self, train: ForecastSeries, val: ForecastSeries) -> FittedDcrnn:
        cfg = self.config
        k, h = cfg.history, cfg.decoder_steps
        n = int(train.inputs.shape[-1])
        mean = float(np.mean(train.inputs))
        std = float(max(np.std(train.inputs), 1e-6))
        support = diffusion_support(train.graph)
        train_idx = _window_index(train, k, h)
        val_idx = _window_index(val, k, h)
        if len(train_idx) == 0 or len(val_idx) == 0:
            raise ValueError(f"DCRNN needs runs longer than history + decoder_steps = {k + h} steps "
                             f"(train has {train.inputs.shape[1]}, validation {val.inputs.shape[1]})")
        rng = np.random.default_rng(cfg.seed)
        if len(val_idx) > cfg.val_windows:
            val_idx = val_idx[np.sort(rng.choice(len(val_idx), cfg.val_windows, replace=False))]
        val_w = _gather(_scale(val, mean, std), val_idx, k, h)
        z_train = _scale(train, mean, std)

        net = _make_net(cfg)
        key = jax.random.PRNGKey(cfg.seed)
        key, init_key = jax.random.split(key)
        params = net.init(init_key, support, jnp.zeros((k, n)), jnp.zeros((h, n)), jnp.float32(0.0),
                          jax.random.PRNGKey(0))["params"]
        train_step = _train_step_fn(cfg.units, cfg.layers, cfg.diffusion_steps, cfg.decoder_steps, cfg.clip_norm)
        opt_state = _optimizer(cfg.clip_norm, cfg.learning_rate).init(params)
        forecast = _make_forecast_fn(cfg)

        def val_mae(p) -> float:
            num = den = 0.0
            bs = cfg.predict_batch
            for lo in range(0, len(val_idx), bs):
                hist, tgt, msk = val_w.history[lo:lo + bs], val_w.target[lo:lo + bs], val_w.mask[lo:lo + bs]
                m = hist.shape[0]
                if m < bs:
                    hist = np.concatenate([hist, np.zeros((bs - m, k, n), np.float32)])
                pred = np.asarray(forecast(p, support, jnp.asarray(hist)))[:m]
                num += float(np.sum(msk * np.abs(pred - tgt)))
                den += float(np.sum(msk))
            return num / max(den, 1.0) * std

        n_batches = len(train_idx) // cfg.batch_size
        if n_batches == 0:
            raise ValueError(f"only {len(train_idx)} training windows for batch size {cfg.batch_size}")
        if cfg.batches_per_epoch is not None:
            n_batches = min(n_batches, cfg.batches_per_epoch)
        best = (math.inf, jax.device_get(params), 0)
        step = 0
        epochs_run = 0
        for epoch in range(1, cfg.epochs + 1):
            t0 = time.perf_counter()
            order = rng.permutation(len(train_idx))[: n_batches * cfg.batch_size]
            losses = []
            for b in range(n_batches):
                w = _gather(z_train, train_idx[order[b * cfg.batch_size:(b + 1) * cfg.batch_size]], k, h)
                key, sk = jax.random.split(key)
                prob = jnp.float32(teacher_probability(step, cfg.ss_decay))
                params, opt_state, loss = train_step(params, opt_state, support, w, prob, sk)
                losses.append(loss)
                step += 1
            train_mae = float(np.mean(jax.device_get(losses))) * std
            v = val_mae(params)
            epochs_run = epoch
            improved = v < best[0]
            if improved:
                best = (v, jax.device_get(params), epoch)
            if self.progress is not None:
                self.progress(f"dcrnn epoch {epoch}/{cfg.epochs}: train MAE {train_mae:.4f}, "
                              f"val MAE {v:.4f}{' *' if improved else ''} ({time.perf_counter() - t0:.1f} s)")
            if epoch - best[2] >= cfg.patience:
                break
        info = {"epochs_run": epochs_run, "best_epoch": best[2], "best_val_mae": best[0],
                "batches_per_epoch": n_batches, "train_windows": int(len(train_idx)),
                "teacher_prob_end": teacher_probability(step, cfg.ss_decay),
                "size": {"layers": cfg.layers, "units": cfg.units, "diffusion_steps": cfg.diffusion_steps}}
        return FittedDcrnn(cfg, jax.tree_util.tree_map(jnp.asarray, best[1]), support, mean, std, n, info)

    def load(self, path: str | os.PathLike, graph: RoadGraph) -> FittedDcrnn:
        meta, arrays = load_model_file(path, NAME)
        cfg = DcrnnConfig(**meta["config"])
        params = traverse_util.unflatten_dict({k: jnp.asarray(v) for k, v in arrays.items()}, sep="/")
        n = int(meta["n_segments"])
        if graph.n_segments != n:
            raise ValueError(f"model was trained on {n} segments, graph has {graph.n_segments}")
        return FittedDcrnn(cfg, params, diffusion_support(graph), float(meta["mean"]), float(meta["std"]), n,
                           dict(meta.get("info", {})))
