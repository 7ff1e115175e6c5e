"""Forecast benchmark: masked metrics, windows, and the ``mtjax-bench forecast`` CLI."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from benchmarks import cli
from benchmarks import forecast as bench
from mtjax.forecast import dataset as fds
from mtjax.forecast import models


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("data") / "tiny"
    fds.save_dataset(fds.tiny_synthetic_dataset(runs=5, steps=70), d)
    return d


def test_masked_metrics__hand_computed():
    pred = np.array([[[1.0, 2.0], [3.0, 4.0]]])  # (B=1, H=2, E=2)
    truth = np.array([[[1.0, 0.0], [2.0, 8.0]]])
    mask = np.array([[[True, True], [True, False]]])
    m = bench.masked_metrics(pred, truth, mask)
    assert m["n"] == 3
    assert m["mae"] == pytest.approx(1.0)
    assert m["rmse"] == pytest.approx(math.sqrt(5.0 / 3.0))
    assert m["mape"] == pytest.approx(0.25)  # the point with truth 0 is skipped
    h1 = bench.MetricSums.of(pred, truth, mask).horizon(1)
    assert (h1["mae"], h1["rmse"], h1["n"]) == (pytest.approx(1.0), pytest.approx(math.sqrt(2.0)), 2)
    assert h1["mape"] == pytest.approx(0.0)


def test_masked_metrics__empty_mask_is_nan():
    m = bench.masked_metrics(np.ones((1, 2, 2)), np.ones((1, 2, 2)), np.zeros((1, 2, 2), bool))
    assert m["n"] == 0 and all(math.isnan(m[k]) for k in ("mae", "rmse", "mape"))


def test_window_starts__fit_history_and_horizon():
    np.testing.assert_array_equal(bench.window_starts(20, history=1, horizon=5, stride=4), [0, 4, 8, 12])
    np.testing.assert_array_equal(bench.window_starts(20, history=3, horizon=5, stride=4), [2, 6, 10, 14])
    assert bench.window_starts(5, history=1, horizon=5, stride=1).size == 0


def _run(argv, capsys):
    rc = cli.main(["forecast", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_forecast_cli__quick_run_writes_json_and_csv(data_dir, tmp_path, capsys):
    out_dir = tmp_path / "out"
    rc, out, err = _run(["--data", str(data_dir), "--quick", "--horizons", "5,10", "--out", str(out_dir),
                         "--json", "--save-models", "--seed", "3"], capsys)
    assert rc == 0, err
    report = json.loads((out_dir / "forecast.json").read_text())
    assert json.loads(out.strip().splitlines()[-1]) == report
    assert report["errors"] == {}
    assert set(report["results"]) == {"const", "var", "dcrnn", "propagation"}
    for name, res in report["results"].items():
        assert set(res) == {"5", "10"}
        assert set(res["10"]) >= {"mae", "rmse", "mape"} and res["10"]["mae"] >= 0
        assert report["fit_s"][name] >= 0 and report["predict_s"][name] >= 0
    assert report["windows"] <= 8 and report["seed"] == 3
    with (out_dir / "forecast.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 8 and {r["status"] for r in rows} == {"ok"}
    assert "MAE" in out and "*" in out and "dcrnn epoch 1/" in err
    assert sorted(p.name for p in (out_dir / "models").iterdir()) == [
        "const.npz", "dcrnn.npz", "propagation.npz", "var.npz"]


def test_forecast_cli__failing_model_is_reported_and_others_run(data_dir, capsys, monkeypatch):
    class Broken:
        name = "broken"
        history = 1

        def fit(self, train, val):
            raise RuntimeError("cannot fit this")

    monkeypatch.setitem(models.MODELS, "broken", models.ModelSpec("broken", "always fails", lambda o: Broken()))
    rc, out, _ = _run(["--data", str(data_dir), "--quick", "--models", "const,broken", "--horizons", "5",
                       "--json"], capsys)
    assert rc == 0
    report = json.loads(out.strip().splitlines()[-1])
    assert report["errors"] == {"broken": "RuntimeError: cannot fit this"}
    assert "const" in report["results"] and "broken failed: RuntimeError" in out


def test_forecast_cli__list_shows_models(capsys):
    rc, out, _ = _run(["--list"], capsys)
    assert rc == 0 and [line.split()[0] for line in out.splitlines()] == list(models.MODELS)


@pytest.mark.parametrize("case", ["unknown_model", "missing_dir", "nan", "hash", "horizon", "context", "no_data"])
def test_forecast_cli__bad_input_exits_2_with_one_line(case, data_dir, tmp_path, capsys):
    argv = ["--data", str(data_dir), "--quick", "--models", "const"]
    expect = {"unknown_model": "unknown model 'lstm'", "missing_dir": "not found", "nan": "NaN",
              "hash": "hash mismatch", "horizon": "needs 101 steps per test run",
              "context": "68 steps of history (--context) needs 73 steps", "no_data": "--data"}[case]
    if case == "unknown_model":
        argv[4] = "const,lstm"
    elif case == "missing_dir":
        argv[1] = str(tmp_path / "nope")
    elif case == "nan":
        ds = fds.load_dataset(data_dir)
        bad = tmp_path / "bad"
        fds.save_dataset(ds, bad)
        arrays = dict(np.load(bad / "dataset.npz"))
        arrays["mean_speed"][0, 0, 0] = np.nan
        np.savez_compressed(bad / "dataset.npz", **arrays)
        argv[1] = str(bad)
    elif case == "hash":
        argv += ["--expect-sha256", "f" * 64]
    elif case == "horizon":
        argv += ["--horizons", "10,100"]
    elif case == "context":  # the error names the setting that asked for the history, not --history
        argv += ["--horizons", "5", "--context", "68"]
    else:
        argv = argv[2:]
    rc, out, err = _run(argv, capsys)
    assert rc == 2
    assert expect in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert err.startswith("mtjax-bench forecast: error:")


def test_forecast_cli__console_entry_point_has_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "benchmarks.cli", "forecast", "--data", str(tmp_path / "nope")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [f"mtjax-bench forecast: error: dataset directory not found: "
                                                f"{tmp_path / 'nope'}"]


def test_forecast_cli__every_model_scored_on_the_windows_of_the_longest_history(data_dir, tmp_path, capsys):
    # 170-step runs, horizon 5: propagation's 61-step context candidate fits (61 + 5 <= 170, validation
    # 170 >= 61 + 100), so every model's windows start at step 60; CONST alone starts at 0 unless
    # --context asks for the same.
    longer = tmp_path / "longer"
    fds.save_dataset(fds.tiny_synthetic_dataset(runs=5, steps=170), longer)

    def windows(*extra, data=longer):
        rc, out, err = _run(["--data", str(data), "--horizons", "5", "--stride", "1", "--json", *extra], capsys)
        assert rc == 0, err
        doc = json.loads(out.strip().splitlines()[-1])
        return doc["windows"], doc["context_steps"]

    assert windows("--models", "const,propagation") == (105, 61)  # t = 60..164 in the one test run
    assert windows("--models", "const") == (165, 1)
    assert windows("--models", "const", "--context", "61") == (105, 61)
    # 70-step runs: the validation runs cannot score 100 steps after 61 of history, so the candidate
    # is left out (said on stderr) and the windows start at step 0
    rc, out, err = _run(["--data", str(data_dir), "--models", "const,propagation", "--horizons", "5", "--json"],
                        capsys)
    assert rc == 0 and "candidate is left out" in err
    assert json.loads(out.strip().splitlines()[-1])["context_steps"] == 1


def test_forecast_cli__out_never_replaces_a_users_files(data_dir, tmp_path, capsys):
    """A folder of the user's is refused before any fitting, a file as --out too; --overwrite keeps other files."""
    user = tmp_path / "mine"
    user.mkdir()
    (user / "forecast.json").write_text("my notes\n")
    argv = ["--data", str(data_dir), "--quick", "--models", "const", "--horizons", "5"]
    rc, out, err = _run([*argv, "--out", str(user)], capsys)
    assert rc == 2 and "not empty and was not written by `mtjax-bench forecast`" in err
    assert "fitted" not in err and (user / "forecast.json").read_text() == "my notes\n"
    (tmp_path / "afile").write_text("x")
    for bad in (tmp_path / "afile", tmp_path / "afile" / "sub"):
        rc, _, err = _run([*argv, "--out", str(bad)], capsys)
        assert rc == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert (tmp_path / "afile").read_text() == "x"
    own = tmp_path / "own"
    assert _run([*argv, "--out", str(own)], capsys)[0] == 0
    assert _run([*argv, "--out", str(own)], capsys)[0] == 0  # its own output, same options: refreshed
    again = subprocess.run([sys.executable, "-m", "benchmarks.cli", "forecast", *argv, "--out", str(own)],
                           capture_output=True, text=True, timeout=300)  # another process: the same configuration
    assert again.returncode == 0, again.stderr
    (user / "keep.txt").write_text("keep\n")
    (user / "forecast.json").unlink()
    assert _run([*argv, "--out", str(user), "--overwrite"], capsys)[0] == 0
    assert (user / "keep.txt").read_text() == "keep\n" and json.loads((user / "forecast.json").read_text())["models"]
