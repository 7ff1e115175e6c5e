"""``mtjax report`` helpers and bad input (the end-to-end report runs in the tiny-sweep test)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from experiments.cli import main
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
