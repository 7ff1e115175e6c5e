"""Forecasting benchmark: the paper's table (CONST, VAR, DCRNN, propagation).

Protocol: the dataset is split by run (70 % train, 10 % validation, 20 % test;
:func:`mtjax.forecast.dataset.split_by_run`). Every model is fitted on the
training runs (validation for early stopping), then scored on rolling windows
over the test runs: a window starts at step ``t`` (``t = K-1, K-1+stride, ...``
while ``t + max(horizons) <= T-1``), the model gets the ``K`` filled
observations ending at ``t`` and rolls out ``max(horizons)`` steps, and the
horizon-``H`` scores compare the forecasts with the truth at ``t+1 .. t+H``
(all ``H`` steps pooled). The same windows serve every model and horizon.

Metrics are masked: only points where the target exists count; MAPE also
skips points whose truth is 0, and is a fraction (not percent). The per-step
values come from :mod:`mtjax.metrics`; here they are turned back into sums so
that chunks of windows and steps ``1..H`` pool exactly. A metric over no
point is reported as NaN (``null`` in JSON), not 0.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax.numpy as jnp
import numpy as np

from experiments.common import CliError
from experiments.outdir import OutputFolder, claim_folder, config_of
from experiments.validate import COUNT, SEED, STEPS, number_list
from mtjax import metrics
from mtjax.files import write_text_atomic
from mtjax.forecast import dataset as fds
from mtjax.forecast import models as fmodels
from mtjax.forecast.base import FittedForecaster

__all__ = [
    "BenchmarkInputError",
    "ForecastBenchConfig",
    "MetricSums",
    "masked_metrics",
    "window_starts",
    "evaluate",
    "run_benchmark",
    "format_table",
    "write_outputs",
    "add_arguments",
    "main_from_args",
]

Progress = Callable[[str], None]


class BenchmarkInputError(ValueError):
    """Bad benchmark input (one-line message, exit code 2 at the CLI)."""


@dataclasses.dataclass(frozen=True)
class ForecastBenchConfig:
    """One benchmark run.

    Attributes:
      data: dataset directory.
      models: registry names, in table order.
      horizons: forecast horizons in steps.
      history: input window ``K`` (the paper: 1).
      stride: steps between window starts in a test run.
      target: ``"rv_rate"`` or ``"count"``.
      truth: ``"est"`` (crowdsensed) or ``"true"`` (simulator) series.
      seed: model seed.
      max_windows: cap on test windows (evenly spaced subset), ``None``: all.
      quick: tiny DCRNN and at most 8 windows, for smoke tests.
      expect_sha256: network hash the dataset must carry.
      save_models: directory for the fitted models, ``None``: not saved.
      context: windows start where this many steps of history exist, at
        least (``None``: the longest history any listed model reads). Runs of
        separate model sets on the same windows give it equal.
    """

    data: str
    models: tuple[str, ...] = ("const", "var", "dcrnn", "propagation")
    horizons: tuple[int, ...] = (10, 50, 100)
    history: int = 1
    stride: int = 10
    target: str = "rv_rate"
    truth: str = "est"
    seed: int = 0
    max_windows: int | None = None
    quick: bool = False
    expect_sha256: str | None = None
    save_models: str | None = None
    dcrnn_epochs: int | None = None
    dcrnn_units: int | None = None
    dcrnn_batches: int | None = None
    context: int | None = None


class MetricSums(NamedTuple):
    """Per-forecast-step sums, so any horizon's pooled metrics follow by a prefix sum.

    All ``(H,) float64``: ``abs_err`` sum of ``|y - yhat|``, ``sq_err`` of
    ``(y - yhat)^2``, ``count`` masked points; ``ape`` sum of ``|y - yhat| / |y|``
    and ``ape_count`` points over masked points with ``y != 0``.
    """

    abs_err: np.ndarray
    sq_err: np.ndarray
    count: np.ndarray
    ape: np.ndarray
    ape_count: np.ndarray

    @staticmethod
    def of(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> "MetricSums":
        """Sums over windows and segments of ``(B, H, E)`` arrays, per step (via :mod:`mtjax.metrics`)."""
        p = jnp.asarray(pred, jnp.float32)
        y = jnp.asarray(truth, jnp.float32)
        m = jnp.asarray(mask, bool)
        ax = (0, 2)
        n = np.asarray(metrics.valid_count(p, m, axis=ax, truth=y), np.float64)
        m = m & jnp.isfinite(y)
        n_ape = np.asarray(metrics.valid_count(p, m & (y != 0), axis=ax), np.float64)
        mae = np.asarray(metrics.mae(p, y, m, axis=ax), np.float64)
        rmse = np.asarray(metrics.rmse(p, y, m, axis=ax), np.float64)
        mape = np.asarray(metrics.mape(p, y, m, axis=ax), np.float64)
        return MetricSums(mae * n, rmse**2 * n, n, mape * n_ape, n_ape)

    def __add__(self, other: "MetricSums") -> "MetricSums":  # type: ignore[override]
        return MetricSums(*(a + b for a, b in zip(self, other)))

    def horizon(self, h: int) -> dict[str, float]:
        """Pooled ``{mae, rmse, mape, n}`` over steps ``1..h`` (NaN when no point counts)."""
        s = [float(np.sum(a[:h])) for a in self]
        n, n_ape = s[2], s[4]
        nan = float("nan")
        return {"mae": s[0] / n if n else nan, "rmse": math.sqrt(s[1] / n) if n else nan,
                "mape": s[3] / n_ape if n_ape else nan, "n": int(n)}


def masked_metrics(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """MAE, RMSE, MAPE over the points where ``mask`` (MAPE: and ``truth != 0``).

    Args:
      pred, truth: ``(B, H, E)`` values in target units.
      mask: ``(B, H, E) bool``.
    """
    return MetricSums.of(pred, truth, mask).horizon(np.asarray(pred).shape[1])


def window_starts(n_steps: int, *, history: int, horizon: int, stride: int) -> np.ndarray:
    """Window end steps ``t`` with ``t >= history-1`` and ``t + horizon <= n_steps-1``."""
    return np.arange(history - 1, n_steps - horizon, stride)


def evaluate(model: FittedForecaster, test: fds.ForecastSeries, starts: np.ndarray, *, history: int,
             horizon: int, chunk: int = 64) -> tuple[MetricSums, float]:
    """Rolls ``model`` out on every (run, start) window; returns sums and predict seconds.

    Args:
      starts: ``(W, 2) int`` ``(run, t)`` pairs.
      chunk: windows per ``predict`` call; the last chunk is padded so every
        call has the same shape (jitted models compile once).
    """
    total: MetricSums | None = None
    seconds = 0.0
    past = np.arange(-history + 1, 1)
    fut = np.arange(1, horizon + 1)
    for lo in range(0, len(starts), chunk):
        part = starts[lo:lo + chunk]
        m = len(part)
        padded = np.concatenate([part, np.repeat(part[-1:], chunk - m, axis=0)]) if m < chunk else part
        run, t = padded[:, 0:1], padded[:, 1:2]
        hist = test.inputs[run, t + past]
        t0 = time.perf_counter()
        pred = np.asarray(model.predict(hist, horizon))[:m]
        seconds += time.perf_counter() - t0
        if pred.shape != (m, horizon, test.inputs.shape[-1]):
            raise ValueError(f"predict returned shape {pred.shape}, expected {(m, horizon, test.inputs.shape[-1])}")
        if not np.all(np.isfinite(pred)):
            raise ValueError("predict returned NaN/inf")
        sums = MetricSums.of(pred, test.targets[part[:, 0:1], part[:, 1:2] + fut], test.mask[part[:, 0:1],
                                                                                            part[:, 1:2] + fut])
        total = sums if total is None else total + sums
    assert total is not None
    return total, seconds


def _context_source(cfg: ForecastBenchConfig, context: int, forecasters: dict) -> str:
    """Which setting asked for ``context`` steps of history, for the error that says the test runs are too short."""
    if cfg.context and cfg.context == context:
        return "--context"
    if cfg.history == context:
        return "--history"
    readers = [n for n, f in forecasters.items() if int(getattr(f, "context_steps", 0)) == context]
    return f"read by {', '.join(readers)}" if readers else "--history"


def _select_windows(n_runs: int, n_steps: int, cfg: ForecastBenchConfig) -> np.ndarray:
    h = max(cfg.horizons)
    ts = window_starts(n_steps, history=cfg.history, horizon=h, stride=cfg.stride)
    pairs = np.array([(r, t) for r in range(n_runs) for t in ts], dtype=np.int64).reshape(-1, 2)
    cap = 8 if cfg.quick and cfg.max_windows is None else cfg.max_windows
    if cap is not None and len(pairs) > cap:
        pairs = pairs[np.linspace(0, len(pairs) - 1, cap).round().astype(int)]
    return pairs


def _model_options(cfg: ForecastBenchConfig, progress: Progress | None) -> fmodels.ModelOptions:
    dc = fmodels.quick_dcrnn_config() if cfg.quick else fmodels.dcrnn.DcrnnConfig()
    over = {k: v for k, v in (("epochs", cfg.dcrnn_epochs), ("units", cfg.dcrnn_units),
                              ("batches_per_epoch", cfg.dcrnn_batches)) if v is not None}
    return fmodels.ModelOptions(history=cfg.history, seed=cfg.seed, dcrnn=dataclasses.replace(dc, **over),
                                progress=progress)


def _check_config(cfg: ForecastBenchConfig) -> None:
    unknown = [m for m in cfg.models if m not in fmodels.MODELS]
    if unknown:
        raise BenchmarkInputError(f"unknown model {unknown[0]!r}; available: {', '.join(fmodels.MODELS)}")
    if not cfg.models:
        raise BenchmarkInputError("no models given")
    if not cfg.horizons or min(cfg.horizons) < 1:
        raise BenchmarkInputError(f"horizons must be positive integers, got {list(cfg.horizons)}")
    if cfg.history < 1 or cfg.stride < 1:
        raise BenchmarkInputError(f"--history and --stride must be >= 1 (got {cfg.history}, {cfg.stride})")
    if cfg.max_windows is not None and cfg.max_windows < 1:
        raise BenchmarkInputError(f"--max-windows must be >= 1, got {cfg.max_windows}")
    if cfg.target not in ("rv_rate", "count") or cfg.truth not in ("est", "true"):
        raise BenchmarkInputError(f"bad --target/--truth {cfg.target!r}/{cfg.truth!r}")


def run_benchmark(cfg: ForecastBenchConfig, progress: Progress | None = None) -> dict[str, Any]:
    """Fits and scores every model; a failing model is reported, the others still run.

    Returns:
      The report (JSON-able except for NaN, see :func:`write_outputs`).

    Raises:
      BenchmarkInputError, DatasetError: bad configuration or data.
    """
    say = progress or (lambda _msg: None)
    _check_config(cfg)
    ds = fds.load_dataset(cfg.data, expect_sha256=cfg.expect_sha256)
    split = fds.split_by_run(ds)
    test_ds = split.test
    options = _model_options(cfg, progress)
    forecasters, failed = {}, {}
    for name in cfg.models:
        try:
            forecasters[name] = fmodels.make_forecaster(name, options)
        except Exception as e:  # a failing model must not stop the others
            failed[name] = f"{type(e).__name__}: {e}".splitlines()[0]
    room = test_ds.n_steps - max(cfg.horizons)  # history steps a test window can give
    for name, f in forecasters.items():
        if not hasattr(f, "limited_to"):
            continue
        kept = f.limited_to(max(room, cfg.history), train_steps=split.train.n_steps, val_steps=split.val.n_steps)
        if kept is not f:
            say(f"{name}: its {f.context_steps}-step candidate is left out (test runs of {test_ds.n_steps} steps leave "
                f"{room} steps of history; train / validation runs have {split.train.n_steps} / "
                f"{split.val.n_steps} steps)")
            forecasters[name] = kept
    # Every model is scored on the same windows: those with the longest history any model reads.
    context = max([cfg.history, cfg.context or 1]
                  + [int(getattr(f, "context_steps", cfg.history)) for f in forecasters.values()])
    need = context + max(cfg.horizons)
    if test_ds.n_steps < need:
        raise BenchmarkInputError(
            f"horizon {max(cfg.horizons)} with {context} steps of history ({_context_source(cfg, context, forecasters)}) "
            f"needs {need} steps per test run, but the test part has {test_ds.n_steps} (split {split.mode})")
    train, val, test = (fds.target_series(p, target=cfg.target, truth=cfg.truth) for p in split[:3])
    starts = _select_windows(test_ds.n_runs, test_ds.n_steps, dataclasses.replace(cfg, history=context))
    say(f"split {split.description}; {len(starts)} test windows (history {context} steps, every model)")
    h_max = max(cfg.horizons)
    report: dict[str, Any] = {
        "command": "forecast", "data": str(cfg.data), "network": ds.network, "network_sha256": ds.network_sha256,
        "scenario": ds.scenario, "target": cfg.target, "truth": cfg.truth, "history": cfg.history,
        "context_steps": context, "stride": cfg.stride, "seed": cfg.seed, "quick": cfg.quick, "split": split.description,
        "windows": int(len(starts)), "horizons": list(cfg.horizons), "models": list(cfg.models),
        "results": {}, "fit_s": {}, "predict_s": {}, "errors": dict(failed), "info": {},
    }
    for name, msg in failed.items():
        say(f"{name}: failed: {msg}")
    for name in forecasters:
        try:
            forecaster = forecasters[name]
            say(f"{name}: fitting")
            t0 = time.perf_counter()
            fitted = forecaster.fit(train, val)
            fit_s = time.perf_counter() - t0
            say(f"{name}: fitted in {fit_s:.2f} s; predicting {len(starts)} windows x {h_max} steps")
            sums, predict_s = evaluate(fitted, test, starts, history=context, horizon=h_max)
            if cfg.save_models is not None:
                fitted.save(Path(cfg.save_models) / f"{name}.npz")
        except Exception as e:  # a failing model must not stop the others
            msg = f"{type(e).__name__}: {e}".splitlines()[0]
            report["errors"][name] = msg
            say(f"{name}: failed: {msg}")
            continue
        report["results"][name] = {str(h): sums.horizon(h) for h in cfg.horizons}
        report["fit_s"][name] = fit_s
        report["predict_s"][name] = predict_s
        report["info"][name] = dict(fitted.info)
    return report


def _best(report: dict[str, Any], horizon: int, metric: str) -> set[str]:
    vals = {m: r[str(horizon)][metric] for m, r in report["results"].items()}
    vals = {m: v for m, v in vals.items() if v == v}
    if not vals:
        return set()
    lo = min(vals.values())
    return {m for m, v in vals.items() if v == lo}


def format_table(report: dict[str, Any]) -> str:
    """The paper's layout: rows horizon x metric, one column per model, best marked ``*``."""
    models = report["models"]
    width = max(12, *(len(m) + 2 for m in models))
    head = f"{'Horizon':<11}{'Metric':<8}" + "".join(f"{m.upper():>{width}}" for m in models)
    ctx = int(report.get("context_steps", report["history"]))
    start = f"from step {ctx - 1} on, where every model has its {ctx} steps of input; " if ctx > report["history"] else ""
    lines = [
        f"Forecast target: {report['target']} (truth {report['truth']}), data {report['data']}",
        f"Split: {report['split']}",
        f"Windows: {report['windows']} (stride {report['stride']}, history {report['history']}, {start}"
        "errors pooled over steps t+1..t+H)",
        head, "-" * len(head),
    ]
    for h in report["horizons"]:
        for j, metric in enumerate(("mae", "rmse", "mape")):
            best = _best(report, h, metric)
            row = f"{(str(h) + ' steps') if j == 0 else '':<11}{metric.upper():<8}"
            for m in models:
                if m in report["results"]:
                    v = report["results"][m][str(h)][metric]
                    cell = "n/a" if v != v else f"{v:.4f}" + ("*" if m in best else " ")
                else:
                    cell = "failed "
                row += f"{cell:>{width}}"
            lines.append(row)
        lines.append("-" * len(head))
    for label, key in (("fit s", "fit_s"), ("predict s", "predict_s")):
        row = f"{label:<19}"
        for m in models:
            v = report[key].get(m)
            row += f"{'-' if v is None else f'{v:.2f} ':>{width}}"
        lines.append(row)
    lines.append("* best per row (lowest); MAPE skips points whose truth is 0")
    if "compile_cache" in report:
        lines.append("fit s / predict s include XLA compilation"
                     + (" unless JAX's persistent compilation cache (on) already held these shapes"
                        if report["compile_cache"] else " (persistent compilation cache off)"))
    for m, msg in report["errors"].items():
        lines.append(f"{m} failed: {msg}")
    return "\n".join(lines)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        v = float(x)
        return v if math.isfinite(v) else None
    return x


def report_json(report: dict[str, Any]) -> str:
    """One-line JSON of the report (NaN/inf written as ``null``)."""
    return json.dumps(_jsonable(report), allow_nan=False, separators=(",", ":"))


def write_outputs(report: dict[str, Any], out_dir: str | Path | OutputFolder) -> tuple[Path, Path]:
    """Writes ``forecast.json`` and ``forecast.csv`` (one row per model and horizon).

    ``out_dir``: a claimed :class:`~experiments.outdir.OutputFolder` (the files are recorded as its
    own), or a plain folder path (created if missing; its files of those names are replaced).
    """
    if isinstance(out_dir, OutputFolder):
        jpath, cpath = out_dir.own("forecast.json"), out_dir.own("forecast.csv")
    else:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        jpath, cpath = out / "forecast.json", out / "forecast.csv"
    write_text_atomic(jpath, json.dumps(_jsonable(report), indent=1, allow_nan=False) + "\n")
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(["model", "horizon", "mae", "rmse", "mape", "n_points", "fit_s", "predict_s", "status"])
    for m in report["models"]:
        if m in report["results"]:
            for h in report["horizons"]:
                r = report["results"][m][str(h)]
                w.writerow([m, h, r["mae"], r["rmse"], r["mape"], r["n"], report["fit_s"][m],
                            report["predict_s"][m], "ok"])
        else:
            w.writerow([m, "", "", "", "", "", "", "", "failed: " + report["errors"].get(m, "")])
    write_text_atomic(cpath, buf.getvalue())
    return jpath, cpath


# --------------------------------------------------------------------------- CLI


def _int_list(text: str) -> tuple[int, ...]:
    return tuple(number_list(STEPS)(text))


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Registers the ``forecast`` subcommand's options."""
    p.add_argument("--data", help="dataset directory (dataset.npz + meta.json)")
    p.add_argument("--models", default="const,var,dcrnn,propagation",
                   help="comma-separated models, in table order (default: %(default)s; see --list)")
    p.add_argument("--horizons", type=_int_list, default=(10, 50, 100),
                   help="comma-separated horizons in steps (default: 10,50,100)")
    p.add_argument("--history", type=COUNT, default=1, help="input steps K per forecast (default 1, as in the paper)")
    p.add_argument("--stride", type=COUNT, default=10, help="steps between test window starts (default 10)")
    p.add_argument("--context", type=COUNT, default=None,
                   help="windows start where at least this many steps of history exist (default: the longest "
                        "history a listed model reads, 61 with propagation's context candidate); give the same "
                        "value to score separate runs on the same windows")
    p.add_argument("--target", choices=("rv_rate", "count"), default="rv_rate",
                   help="what is forecast: RV penetration rate (default) or vehicle count")
    p.add_argument("--truth", choices=("est", "true"), default="est",
                   help="series trained on and scored against: crowdsensed estimate (default) or simulator truth")
    p.add_argument("--seed", type=SEED, default=0, help="model seed (default 0)")
    p.add_argument("--max-windows", type=COUNT, default=None, help="cap on test windows (evenly spaced)")
    p.add_argument("--quick", action="store_true", help="smoke test: tiny DCRNN, at most 8 windows")
    p.add_argument("--expect-sha256", default=None, help="refuse data built on another network")
    p.add_argument("--out", default=None,
                   help="write DIR/forecast.json and DIR/forecast.csv (a new or empty folder, or this command's "
                        "own earlier output of the same options; checked before any fitting)")
    p.add_argument("--overwrite", action="store_true",
                   help="write into an --out folder that holds other files (only this command's files are replaced)")
    p.add_argument("--save-models", action="store_true", help="also save fitted models to OUT/models/")
    p.add_argument("--dcrnn-epochs", type=COUNT, default=None, help="DCRNN maximum epochs")
    p.add_argument("--dcrnn-units", type=COUNT, default=None, help="DCRNN hidden units per layer")
    p.add_argument("--dcrnn-batches", type=COUNT, default=None, help="DCRNN batches per epoch")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object on the last line")
    p.add_argument("--list", action="store_true", help="list the models and exit")
    p.add_argument("--no-compile-cache", action="store_true",
                   help="do not use JAX's persistent compilation cache ($MTJAX_CACHE/jax): every run then pays "
                        "XLA compilation inside fit s / predict s")


def _fail(msg: str) -> int:
    print(f"mtjax-bench forecast: error: {msg}", file=sys.stderr)
    return 2


def main_from_args(args: argparse.Namespace) -> int:
    """Runs the ``forecast`` subcommand; returns the exit code (2 on bad input)."""
    if args.list:
        for spec in fmodels.MODELS.values():
            print(f"{spec.name:<12} {spec.description}")
        return 0
    if not args.data:
        return _fail("--data DIR is required (or --list)")
    if args.save_models and not args.out:
        return _fail("--save-models needs --out DIR")
    cfg = ForecastBenchConfig(
        data=args.data, models=tuple(dict.fromkeys(m.strip() for m in args.models.split(",") if m.strip())),
        horizons=tuple(args.horizons), history=args.history, stride=args.stride, target=args.target,
        truth=args.truth, seed=args.seed, max_windows=args.max_windows, quick=args.quick,
        expect_sha256=args.expect_sha256,
        save_models=str(Path(args.out) / "models") if args.save_models else None,
        dcrnn_epochs=args.dcrnn_epochs, dcrnn_units=args.dcrnn_units, dcrnn_batches=args.dcrnn_batches,
        context=args.context,
    )

    def progress(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    folder = None
    if args.out:  # claimed before any fitting: a folder of the user's is refused, not overwritten
        try:
            folder = claim_folder(args.out, "mtjax-bench forecast",
                                  config_of(args, drop=("json", "list"), data=str(Path(args.data).resolve())),
                                  overwrite=args.overwrite)
        except CliError as e:
            return _fail(str(e))
        if args.save_models:
            folder.own("models")
    if not args.no_compile_cache:
        from experiments.common import compilation_cache

        compilation_cache()  # a second run of the same shapes skips XLA compilation (fit_s then excludes it)
    try:
        report = run_benchmark(cfg, progress)
    except (BenchmarkInputError, fds.DatasetError) as e:
        if folder is not None:
            folder.release_if_empty()
        return _fail(str(e))
    except BaseException:
        if folder is not None:
            folder.release_if_empty()
        raise
    report["compile_cache"] = not args.no_compile_cache
    print(format_table(report))
    if folder is not None:
        jpath, cpath = write_outputs(report, folder)
        print(f"wrote {jpath} and {cpath}")
    if args.json:
        print(report_json(report))
    return 0 if not report["errors"] or report["results"] else 1

