"""The experiment CLIs end to end on the embedded city, small."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from experiments.cli import main


@pytest.mark.slow
def test_data_collect__writes_dataset_and_resumes(tmp_path, capsys):
    out = tmp_path / "ds"
    argv = ["data", "collect", "--scenario", "morning,night", "--runs", "3", "--steps", "40", "--workers", "2", "--out", str(out)]
    assert main(argv) == 0
    from mtjax.forecast.dataset import load_dataset

    ds = load_dataset(out)
    assert (ds.n_runs, ds.n_steps) == (3, 40) and ds.scenario == "morning,night" and ds.seeds == (0, 1, 2)
    assert ds.true_mask.any() and ds.est_mask.any()
    assert (ds.est_mask <= ds.true_mask).all()  # an estimate exists only where vehicles are
    runs = sorted(p.name for p in (tmp_path / "ds.runs").glob("run_*.npz"))
    stamp = {p: (tmp_path / "ds.runs" / p).stat().st_mtime_ns for p in runs}
    (tmp_path / "ds.runs" / runs[0]).unlink()  # as if interrupted before this run finished
    capsys.readouterr()
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "resuming: 2 of 3" in err
    assert all((tmp_path / "ds.runs" / p).stat().st_mtime_ns == stamp[p] for p in runs[1:])  # not redone
    damaged = tmp_path / "ds.runs" / runs[1]
    damaged.write_bytes(damaged.read_bytes()[:100])  # a truncated cache file (damage from outside)
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert f"cached run {runs[1]} is damaged" in err and "resuming: 2 of 3" in err
    np.testing.assert_array_equal(load_dataset(out).true_count, ds.true_count)  # collected again, the same run
    assert main(["forecast", "fit", "--data", str(out), "--out", str(tmp_path / "p.npz")]) == 0
    assert (tmp_path / "p.npz").exists() and (tmp_path / "p.prior.npy").exists()


@pytest.mark.slow
def test_route_selection__summary_layout(tmp_path):
    out = tmp_path / "rs"
    argv = ["experiment", "route-selection", "--scenario", "evening", "--seeds", "1", "--steps", "120",
            "--methods", "baseline,paper,ours", "--period", "5", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["config"]["steps"] == 120 and s["config"]["primary_definition"] == "vehicle_weighted"
    run = s["runs"][0]
    for key in ("scenario", "target", "seed", "overall_rv_share", "si_baseline", "si_paper", "si_ours", "reduction",
                "reduction_paper", "by_definition"):  # fmt: skip
        assert key in run, key
    assert set(run["by_definition"]["baseline"]) >= {"pair_mean", "segment_time_mean", "cumulative", "crowdsensed"}
    assert (out / "edge_hist.png").exists() and (out / "edge_shortage.png").exists()
    # rerunning finds every job done
    assert main(argv) == 0


def test_route_selection__bad_input(capsys, tmp_path):
    for argv, needle in (
        (["--scenario", "noon"], "unknown scenario"),
        (["--target", "1.5"], "--target"),
        (["--methods", "magic"], "unknown method"),
        (["--forecaster", str(tmp_path / "none.npz")], "forecaster file not found"),
    ):
        code = main(["experiment", "route-selection", *argv, "--out", str(tmp_path / "x")])
        err = capsys.readouterr().err
        assert code == 2 and needle in err and len(err.strip().splitlines()) == 1


def test_data_collect__bad_input(capsys, tmp_path):
    code = main(["data", "collect", "--scenario", "noon", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and "unknown scenario" in err


def test_forecast_fit__missing_data(capsys, tmp_path):
    code = main(["forecast", "fit", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "p.npz")])
    err = capsys.readouterr().err
    assert code == 2 and "not found" in err


def test_forecast_fit__outputs_are_one_configurations(capsys, tmp_path):
    """The prior and JSON go with one .npz; another dataset or option set never replaces them silently."""
    import dataclasses

    from mtjax.forecast.dataset import save_dataset, tiny_synthetic_dataset

    ds = tiny_synthetic_dataset(runs=4, steps=30)
    save_dataset(ds, tmp_path / "a")
    save_dataset(ds.select_runs([1, 0, 3, 2]), tmp_path / "b")
    blind = save_dataset(dataclasses.replace(ds, est_mask=np.zeros_like(ds.est_mask)), tmp_path / "blind")
    out = tmp_path / "f.npz"
    fit = ["forecast", "fit", "--out", str(out)]
    assert main([*fit, "--data", str(tmp_path / "a")]) == 0
    assert main([*fit, "--data", str(tmp_path / "a")]) == 0  # the same configuration: refreshed
    files = {p: p.read_bytes() for p in (out, tmp_path / "f.prior.npy", tmp_path / "f.json")}
    capsys.readouterr()
    for extra, needle in ((["--data", str(tmp_path / "b")], "another configuration (data_sha256"),
                          (["--data", str(tmp_path / "a"), "--no-self-term"], "another configuration (no_self_term")):
        assert main([*fit, *extra]) == 2
        err = capsys.readouterr().err
        assert needle in err and "--overwrite" in err and len(err.strip().splitlines()) == 1
    assert all(p.read_bytes() == b for p, b in files.items())  # nothing replaced
    assert main([*fit, "--data", str(tmp_path / "b"), "--overwrite"]) == 0
    side = tmp_path / "f.json"  # as written before configurations were recorded: the same command reruns
    side.write_text(json.dumps({k: v for k, v in json.loads(side.read_text()).items() if k != "config"}))
    assert main([*fit, "--data", str(tmp_path / "b")]) == 0 and "config" in json.loads(side.read_text())
    side.write_text(json.dumps({k: v for k, v in json.loads(side.read_text()).items() if k != "config"}))
    assert main([*fit, "--data", str(tmp_path / "a")]) == 2  # another dataset path: not recognisably the same
    assert "of an unrecorded configuration" in capsys.readouterr().err
    # a name that is not .npz would share f.prior.npy / f.json with f.npz
    assert main(["forecast", "fit", "--out", str(tmp_path / "f.v2"), "--data", str(tmp_path / "a")]) == 2
    assert "must end in .npz" in capsys.readouterr().err and not (tmp_path / "f.v2").exists()
    assert main(["forecast", "fit", "--out", str(tmp_path / "g.npz"), "--data", str(blind)]) == 2
    assert "was ever observed by an RV" in capsys.readouterr().err and not (tmp_path / "g.npz").exists()


def test_forecaster_prior__checked_before_any_job(tmp_path):
    """A prior that is unreadable, mis-shaped, NaN or negative is one line before jobs start, not a wrong run."""
    from types import SimpleNamespace

    from experiments.common import CliError
    from experiments.forecast_cmds import load_prior
    from experiments.inputs import check_forecaster
    from mtjax.forecast.dataset import save_dataset, tiny_synthetic_dataset

    ds = tiny_synthetic_dataset(runs=4, steps=30)
    save_dataset(ds, tmp_path / "d")
    out = tmp_path / "f.npz"
    assert main(["forecast", "fit", "--data", str(tmp_path / "d"), "--out", str(out)]) == 0
    net = SimpleNamespace(graph=ds.graph())
    assert check_forecaster(str(out), net) == str(out.resolve())
    assert load_prior(out, ds.n_segments).shape == (ds.n_segments,)
    prior = tmp_path / "f.prior.npy"
    good = np.load(prior)
    for bad, needle in ((np.full_like(good, np.nan), "NaN, inf or negative"), (-good - 1, "NaN, inf or negative"),
                        (good[:3], "expected ({},)".format(ds.n_segments))):
        np.save(prior, bad)
        with pytest.raises(CliError, match=re.escape(needle)) as e:
            check_forecaster(str(out), net)
        assert "f.prior.npy" in str(e.value) and "\n" not in str(e.value)
    prior.write_bytes(b"garbage, not numpy")
    with pytest.raises(CliError, match="not an occupancy prior"):
        check_forecaster(str(out), net)
    prior.unlink()  # no prior at all: the methods run without one (documented)
    assert load_prior(out, ds.n_segments) is None and check_forecaster(str(out), net)



def test_route_selection__capped_spawn_rate_is_said(capsys, tmp_path):
    """A target above 0.95 spawns RVs at rate 1.0, not target + 0.05; the run says so."""
    argv = ["experiment", "route-selection", "--target", "0.98", "--steps", "20", "--methods", "baseline",
            "--seeds", "1", "--out", str(tmp_path / "rs")]  # fmt: skip
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "target 0.98: RVs spawn at rate 1.0 (target + 0.05 = 1.03 is capped)" in err
    s = json.loads((tmp_path / "rs" / "summary.json").read_text())
    assert s["runs"][0]["overall_rv_share"] == pytest.approx(1.0)
