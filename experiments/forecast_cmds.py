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
from experiments.outdir import claim_file, side_file_names
from experiments.validate import RIDGE, nonempty_text
from mtjax.files import atomic_write, write_text_atomic
from mtjax.forecast import propagation
from mtjax.forecast.dataset import DatasetError, load_dataset, split_by_run, target_series


def prior_path(params_path: str | Path) -> Path:
    """Where ``fit`` stores the occupancy prior next to the parameters."""
    p = Path(params_path)
    return p.with_name(p.stem + ".prior.npy")


def add_fit_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=nonempty_text, required=True, help="dataset folder from `mtjax data collect`")
    p.add_argument("--out", type=nonempty_text, required=True, help="parameter file to write (.npz)")
    p.add_argument("--no-self-term", action="store_true", help="the paper's formula literally (no a_e X_t[e] term)")
    p.add_argument("--ridge", type=RIDGE, default=1e-5, help="relative ridge for rank-deficient segments (>= 0; default %(default)g)")
    add_overwrite(p)


def fit(args: argparse.Namespace) -> int:
    out = Path(args.out)
    ours = side_file_names(out.with_suffix(".json"), "written_by", "mtjax forecast fit")
    for p in (out, prior_path(out), out.with_suffix(".json")):
        claim_file(p, overwrite=args.overwrite, ours=ours)
    try:
        ds = load_dataset(args.data)
        split = split_by_run(ds)
    except DatasetError as exc:
        raise CliError(str(exc)) from None
    train = target_series(split.train, target="rv_rate", truth="est")
    test = target_series(split.test, target="rv_rate", truth="est")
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
    meta = {"written_by": "mtjax forecast fit", "data": str(args.data), "network_sha256": ds.network_sha256, "split": split.description,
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
