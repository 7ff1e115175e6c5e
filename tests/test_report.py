"""``mtjax report`` helpers and bad input (the end-to-end report runs in the tiny-sweep test)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

from experiments.cli import main
from experiments.outdir import MANIFEST
from experiments.report import fmt, mean_ci


def test_mean_ci__matches_student_t_interval():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, size=7)
    m, h, n = mean_ci(x)
    lo, hi = stats.t.interval(0.95, len(x) - 1, loc=x.mean(), scale=stats.sem(x))
    assert n == 7 and m == pytest.approx(x.mean()) and h == pytest.approx((hi - lo) / 2)


def test_mean_ci__skips_missing_and_needs_two_for_an_interval():
    assert mean_ci([None, float("nan"), 2.0])[:1] == (2.0,) and np.isnan(mean_ci([2.0])[1])
    m, h, n = mean_ci([])
    assert n == 0 and np.isnan(m) and fmt(m, h) == "–"
    assert fmt(0.1234, 0.01, pct=True, digits=1) == "12.3 ± 1.0 %"


def test_report__bad_input_is_one_line(tmp_path, capsys):
    assert main(["report", str(tmp_path / "none.toml")]) == 2
    assert capsys.readouterr().err.strip() == f"mtjax: error: sweep file not found: {tmp_path / 'none.toml'}"
    toml = tmp_path / "s.toml"
    main(["sweep", "example", "--tiny", "--out", str(toml)])
    capsys.readouterr()
    assert main(["report", str(toml), "--forecast", str(tmp_path / "nope.json")]) == 2
    assert "forecast result file not found" in capsys.readouterr().err
    good = {"command": "forecast", "data": "d", "split": "by run", "windows": 3, "horizons": [10], "target": "count",
            "models": ["var"], "results": {"var": {"10": {"mae": 0.1}}}}
    bad = tmp_path / "f.json"
    for edit, needle in (({"results": "x"}, "models must be a list and results an object"),
                         ({"results": {"var": {"10": {"mae": "0.1"}}}}, "results.var.10.mae is '0.1', not a number"),
                         ({"horizons": None}, "horizons must be a list")):
        bad.write_text(json.dumps({**good, **edit}))
        assert main(["report", str(toml), "--forecast", str(bad), "--out", str(tmp_path / "r" / "R.md")]) == 2
        err = capsys.readouterr().err.strip()
        assert needle in err and "\n" not in err, err
        assert not (tmp_path / "r").exists()  # nothing left behind


def test_report__findings_and_figures_folder_checked_before_any_work(tmp_path, capsys):
    toml = tmp_path / "s.toml"
    main(["sweep", "example", "--tiny", "--out", str(toml)])
    capsys.readouterr()
    latin = tmp_path / "latin.md"
    latin.write_bytes(b"caf\xe9\n")
    for findings, message in ((tmp_path, "a folder, not a file"), (latin, "cannot read it as UTF-8")):
        assert main(["report", str(toml), "--findings", str(findings), "--out", str(tmp_path / "R.md")]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1
    users = tmp_path / "u"
    (users / "report_figures").mkdir(parents=True)
    (users / "report_figures" / "mine.png").write_bytes(b"not mtjax's")
    assert main(["report", str(toml), "--out", str(users / "R.md")]) == 2
    assert "the figures folder" in capsys.readouterr().err and not (users / "R.md").exists()
    assert (users / "report_figures" / "mine.png").read_bytes() == b"not mtjax's"
    earlier = tmp_path / "e"  # figures written before the folder had a manifest, beside an mtjax report
    (earlier / "report_figures").mkdir(parents=True)
    (earlier / "report_figures" / "old.png").write_bytes(b"png")
    (earlier / "R.md").write_text("# mtjax reproduction report\n")
    assert main(["report", str(toml), "--out", str(earlier / "R.md")]) == 0
    assert (earlier / "report_figures" / "old.png").exists() and (earlier / "report_figures" / MANIFEST).exists()
    capsys.readouterr()
    other = tmp_path / "o"
    other.mkdir()
    (other / "report_figures").write_text("a file")
    assert main(["report", str(toml), "--out", str(other / "R.md")]) == 2
    assert "is a file" in capsys.readouterr().err and (other / "report_figures").read_text() == "a file"


def _result(method, rate, seed, wait, entered=100, arrived=80, inside_rv=0, physics="priority", scenario="morning"):
    return {"method": method, "rv_rate": rate, "scenario": scenario, "seed": seed, "physics": physics,
            "avg_waiting_s": wait, "arrived": arrived, "vehicles": entered, "teleports": 0, "collisions": inside_rv,
            "junction_collisions": inside_rv, "metrics": {"steps": 100, "vehicles": entered},
            "collision_pairs": {"pairs": inside_rv, "inside": inside_rv, "outside": 0, "inside_rv_rv": inside_rv,
                                "inside_rv_hv": 0, "inside_hv_hv": 0, "inside_rv_controlled": {"total": inside_rv}}}  # fmt: skip


def test_physics_section__targets_compare_the_best_controller_with_the_best_baseline(tmp_path):
    from experiments.report_coordination import physics_section

    rows = []
    for seed in (0, 1):
        rows += [_result("tl", 0.8, seed, 50.0), _result("notl", 0.8, seed, 100.0), _result("hybrid_rv", 0.8, seed, 45.0),
                 _result("phase", 0.8, seed, 30.0, arrived=85), _result("hybrid", 0.8, seed, 40.0, inside_rv=1),
                 _result("tl", 0.95, seed, 50.0), _result("phase", 0.95, seed, 20.0, entered=90)]  # fmt: skip
    text = "\n".join(physics_section(rows, "city", "made by test", tmp_path, "."))
    # 80 %: phase (30 s) against hybrid_rv (45 s): 0.67x baseline, 0.60x TL, throughput kept, no collision -> met
    assert "| morning | 80% | hybrid_rv | 45.0 | phase | 30.0 | 0.67x | 0.60x | 0.30x | 100 / 85 vs 100 / 80 (ok) | 0 | phase 0, hybrid 2 |" in text
    assert text.count("| yes |\n") + text.endswith("| yes |") >= 1
    # 95 %: phase wins on waiting but entered fewer vehicles than TL: not met
    assert "| morning | 95% | tl | 50.0 | phase | 20.0 | 0.40x | 0.40x |" in text
    assert "90 / 80 vs 100 / 80 (fewer) | 0 | phase 0 | ≤ 0.6x TL | no |" in text
    assert (tmp_path / "coordination_city_priority.png").stat().st_size > 1000


def test_forecast_section__says_which_dcrnn_size_ran_and_whether_the_cache_was_on(tmp_path):
    from experiments.report import forecast_section

    def doc(models, info, cache):
        res = {m: {"10": {"mae": 0.1, "rmse": 0.2, "mape": 0.3}} for m in models}
        return {"command": "forecast", "data": "d/colorado_v2", "split": "by run", "windows": 3, "horizons": [10],
                "target": "rv_rate", "models": models, "results": res, "fit_s": {m: 1.0 for m in models},
                "info": info, "compile_cache": cache}

    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(doc(["var", "propagation"], {}, True)))
    b.write_text(json.dumps(doc(["dcrnn"], {"dcrnn": {"size": {"layers": 2, "units": 64, "diffusion_steps": 2}}}, False)))
    text = "\n".join(forecast_section([a, b]))
    assert "DCRNN size: 2 layers x 64 units, K = 2" in text and "compilation cache" in text
    b.write_text(json.dumps(doc(["dcrnn"], {"dcrnn": {}}, False)))
    assert "not recorded" in "\n".join(forecast_section([b]))
    assert "3 windows (each from step 0 on" in text
    a.write_text(json.dumps(dict(doc(["var", "propagation"], {}, True), windows=2, context_steps=61)))
    mixed = "\n".join(forecast_section([a, b]))  # scored on other windows: said, not merged silently
    assert "**different windows per file** (`a.json`: 2 from step 60; `b.json`: 3 from step 0)" in mixed
    b.write_text(json.dumps(dict(doc(["dcrnn"], {"dcrnn": {}}, False), windows=2, context_steps=61)))
    a.write_text(json.dumps(dict(doc(["var", "propagation"], {"propagation": {
        "fit_on": "context", "val_mae": {"filled": 1.69, "context": 1.57}}}, True), windows=2, context_steps=61)))
    same = "\n".join(forecast_section([a, b]))
    assert "Propagation kept its `context` fit (validation MAE: filled 1.69, context 1.57" in same
    assert "--models dcrnn --target rv_rate --context 61 --horizons 10`" in same  # the flag that gave the same windows
    assert "--models var,propagation --target rv_rate --horizons 10`" in same
    assert "--quick" not in same
    a.write_text(json.dumps(dict(doc(["var"], {}, True), quick=True, horizons=[10, 50, 100])))
    smoke = "\n".join(forecast_section([a]))
    assert "--models var --target rv_rate --quick`" in smoke and "`a.json`: `--quick` runs" in smoke


def test_definition_table__each_definition_paired_against_its_seeds_baseline():
    from experiments.report import _definition_si, _definition_table

    def run(per_segment, **shortage):
        return {"per_segment_si": per_segment, "shortage": shortage}

    base = run([0.2, 0.1, None], vehicle_weighted=0.10, segment_time_mean=0.15)
    # re-routed RVs put vehicles on the third segment (index 0) and left the second one empty
    ours = run([0.2, None, 0.0], vehicle_weighted=0.12, segment_time_mean=0.10)
    assert _definition_si(ours, base, "fixed_set") == pytest.approx(0.1)  # the baseline's two segments, empty = 0
    assert _definition_si(ours, base, "common_segments") == pytest.approx(0.2)  # only the first is in both
    cells = {("net", "night", 0.5, "baseline"): {0: base}, ("net", "night", 0.5, "ours"): {0: ours, 1: ours}}
    lines = _definition_table(cells, "net", [("night", 0.5)], ["ours", "paper"])
    row = next(line for line in lines if line.startswith("| night"))
    cols = [c.strip() for c in row.strip("|").split("|")]
    assert cols[:4] == ["night", "50%", "ours", "1"]  # seed 1 has no baseline: not paired
    assert cols[4] == "-20.0 %"  # vehicle-weighted: 1 - 0.12 / 0.10
    assert cols[6] == "33.3 %"  # segment time-mean: the denominator effect
    assert cols[8] == "–"  # pair_mean: not in these runs
    assert not any(line.startswith("| night | 50% | paper") for line in lines)
