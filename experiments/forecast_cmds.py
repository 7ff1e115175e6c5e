"""``mtjax forecast fit``: fit the graph-propagation model the coordinator uses."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.common import CliError, add_overwrite
from experiments.outdir import claim_file, config_difference, config_of, side_file_names
from experiments.validate import RIDGE, nonempty_text
from mtjax.files import atomic_write, file_sha256, write_text_atomic
from mtjax.forecast import propagation
from mtjax.forecast.dataset import DATA_FILE, DatasetError, load_dataset, split_by_run, target_series


def prior_path(params_path: str | Path) -> Path:
    """Where ``fit`` stores the occupancy prior next to the parameters."""
    p = Path(params_path)
    return p.with_name(p.stem + ".prior.npy")


def load_prior(params_path: str | Path, n_segments: int) -> np.ndarray | None:
    """The occupancy prior beside a forecaster, ``(n_segments,) float32`` vehicles, or None when it has none.

    Raises:
      ValueError: one line naming the file, when it is unreadable, of another shape, not finite or negative.
    """
    p = prior_path(params_path)
    if not p.exists():
        return None
    try:
        prior = np.load(p, allow_pickle=False)
    except (OSError, EOFError, ValueError) as exc:
        raise ValueError(f"{p}: not an occupancy prior (.npy from `mtjax forecast fit`): {str(exc)[:80]}") from None
    if prior.shape != (n_segments,) or not np.issubdtype(prior.dtype, np.number):
        raise ValueError(f"{p}: an occupancy prior of shape {prior.shape} ({prior.dtype}), expected ({n_segments},) numbers")
    if not np.isfinite(prior).all() or (prior < 0).any():
        bad = int(np.sum(~np.isfinite(prior) | (np.nan_to_num(prior) < 0)))
        raise ValueError(f"{p}: {bad} of {n_segments} prior values are NaN, inf or negative")
    return prior.astype(np.float32)


def add_fit_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=nonempty_text, required=True, help="dataset folder from `mtjax data collect`")
    p.add_argument("--out", type=nonempty_text, required=True, help="parameter file to write (.npz)")
    p.add_argument("--no-self-term", action="store_true", help="the paper's formula literally (no a_e X_t[e] term)")
    p.add_argument("--ridge", type=RIDGE, default=1e-5, help="relative ridge for rank-deficient segments (>= 0; default %(default)g)")
    add_overwrite(p)


def _fit_config(args: argparse.Namespace, data_sha256: str) -> dict:
    """What changes the fitted files: the dataset (its content hash) and the fit's options."""
    return config_of(args, drop=("data",), data_sha256=data_sha256)


def _claim_outputs(out: Path, config: dict, overwrite: bool, data: str) -> None:
    """The forecaster, its prior and its JSON: new, this configuration's earlier output, or ``--overwrite``.

    A JSON from before configurations were recorded counts as this configuration's when it names the
    same ``--data`` path and self term.
    """
    side = out.with_suffix(".json")
    written = side_file_names(side, "written_by", "mtjax forecast fit")
    for p in (out, prior_path(out), side):
        claim_file(p, overwrite=overwrite, ours=written)
    if overwrite or not side.exists() or not written(side):
        return
    try:
        doc = json.loads(side.read_text())
        old = doc.get("config")
    except (OSError, ValueError, AttributeError):
        doc, old = {}, None
    if old is None and doc.get("data") == data and doc.get("self_term") == (not config.get("no_self_term")):
        return
    if old != config:
        what = "of an unrecorded configuration" if not isinstance(old, dict) else \
            f"of another configuration ({config_difference(old, config)})"
        raise CliError(f"--out {out} holds a forecaster {what}; give another --out, or --overwrite to replace it")


def fit(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.suffix != ".npz":  # the prior and the JSON are named after its stem: one forecaster per stem
        raise CliError(f"--out {out} must end in .npz (its prior and JSON are named after it: "
                       f"{out.stem}.prior.npy, {out.stem}.json)")  # fmt: skip
    try:
        ds = load_dataset(args.data)
        split = split_by_run(ds)
    except DatasetError as exc:
        raise CliError(str(exc)) from None
    config = _fit_config(args, file_sha256(Path(args.data) / DATA_FILE))
    _claim_outputs(out, config, args.overwrite, str(args.data))
    train = target_series(split.train, target="rv_rate", truth="est")
    test = target_series(split.test, target="rv_rate", truth="est")
    if not split.train.est_mask[:, 1:].any():
        raise CliError(f"dataset {args.data}: no segment of the training runs ({split.description}) was ever "
                       "observed by an RV (est_mask all False): nothing to fit")  # fmt: skip
    t0 = time.perf_counter()
    params = propagation.fit(train.graph, jnp.asarray(train.inputs), self_loop=not args.no_self_term, ridge=args.ridge)
    jax.block_until_ready(params)
    fit_s = time.perf_counter() - t0
    step = jax.jit(jax.vmap(lambda x: propagation.predict(params, test.graph, x)))
    xin = test.inputs[:, :-1]
    pred = np.asarray(step(jnp.asarray(xin.reshape(-1, xin.shape[-1])))).reshape(xin.shape)
    m = test.mask[:, 1:]
    mae = float(np.abs(pred - test.targets[:, 1:])[m].mean()) if m.any() else float("nan")
    const = float(np.abs(test.inputs[:, :-1] - test.targets[:, 1:])[m].mean()) if m.any() else float("nan")
    propagation.save(out, params)
    meta = {"written_by": "mtjax forecast fit", "config": config, "data": str(args.data), "network_sha256": ds.network_sha256, "split": split.description,
            "self_term": not args.no_self_term, "fit_s": round(fit_s, 3), "test_one_step_mae": mae,
            "const_one_step_mae": const}  # fmt: skip
    blind = split.train.true_mask & ~split.train.est_mask  # held vehicles, sent no report
    unseen = ~split.train.est_mask
    prior = np.where(unseen.sum((0, 1)) > 0, (split.train.true_count * unseen).sum((0, 1)) / np.maximum(unseen.sum((0, 1)), 1), 0.0)
    atomic_write(prior_path(out), lambda tmp: np.save(tmp, prior.astype(np.float32)), suffix=".npy")
    meta["blind_share_of_occupied"] = float(blind.sum() / max(split.train.true_mask.sum(), 1))
    write_text_atomic(out.with_suffix(".json"), json.dumps(meta, indent=1) + "\n")
    print(f"fitted on {split.description} in {fit_s:.2f} s; one-step test MAE {mae:.4f} (CONST {const:.4f})")
    print(f"wrote {out} and {prior_path(out)} (mean vehicles per segment at steps without RV reports)")
    return 0
