"""``mtjax data visibility``: per-run and pooled shares of the true deficit, one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments.cli import main
from experiments.visibility_cmds import visibility_rows
from mtjax.forecast import dataset as fds
from tests.test_shortage import ref_visibility


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("vis") / "tiny"
    fds.save_dataset(fds.tiny_synthetic_dataset(runs=3, steps=40), d)
    return d


def test_visibility__rows_match_numpy_and_pool_by_adding(data_dir):
    ds = fds.load_dataset(data_dir)
    rows = visibility_rows(ds, 0.5)
    assert [r["run"] for r in rows] == [0, 1, 2, "all"]
    for r in range(3):
        ref = ref_visibility(ds.true_count[r], ds.true_rv_rate[r], ds.true_mask[r], ds.est_count[r], ds.est_rv_rate[r],
                             ds.est_mask[r], 0.5)  # fmt: skip
        for k, v in ref.items():
            assert rows[r][k] == pytest.approx(v, rel=1e-5, abs=1e-3), (r, k)
    pooled = rows[-1]
    assert pooled["deficit"] == pytest.approx(sum(r["deficit"] for r in rows[:3]))
    assert pooled["index"] == pytest.approx(pooled["deficit"] / pooled["vehicle_steps"])
    assert 0.0 <= pooled["unobserved_share"] <= 1.0


def test_visibility_cli__table_and_strict_json(data_dir, capsys):
    assert main(["data", "visibility", "--data", str(data_dir), "--target", "0.5,0.8", "--json"]) == 0
    out = capsys.readouterr().out
    doc = json.loads(out.strip().splitlines()[-1])
    assert [(r["target"], r["run"]) for r in doc["rows"]][-1] == (0.8, "all")
    assert len(doc["rows"]) == 8
    assert "whole seen" in out


def test_visibility_cli__table_keeps_every_digit_of_a_target(data_dir, capsys):
    assert main(["data", "visibility", "--data", str(data_dir), "--target", "0.555,0.5"]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()]
    targets = [r[0] for r in rows if r and r[0][0].isdigit()]
    assert set(targets) == {"0.555", "0.5"}  # not 0.56 / 0.50


def test_visibility_cli__no_deficit_is_null_not_nan(tmp_path, capsys):
    ds = fds.tiny_synthetic_dataset(runs=2, steps=20)
    every_rv = fds.ForecastDataset(**{**ds.__dict__, "true_rv_rate": np.ones_like(ds.true_rv_rate)})
    fds.save_dataset(every_rv, tmp_path / "all_rv")
    assert main(["data", "visibility", "--data", str(tmp_path / "all_rv"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert all(r["deficit"] == 0.0 and r["whole_share"] is None for r in doc["rows"])


@pytest.mark.parametrize("argv, needle", [
    (["--data", "/nonexistent/ds"], "dataset directory not found"),
    (["--data", "{data}", "--target", "1.5"], "--target"),
    (["--data", "{data}", "--target", "nan"], "--target"),
])  # fmt: skip
def test_visibility_cli__bad_input_is_one_line(data_dir, capsys, argv, needle):
    argv = [a.replace("{data}", str(data_dir)) for a in argv]
    assert main(["data", "visibility", *argv]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and needle in err[0] and "Traceback" not in err[0]

