"""``python -m benchmarks.kernels --data``: a file that cannot be benchmarked is one line, never a score."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.kernels import main

N = 611  # Colorado Springs' segments, the benchmark's graph


def _npz(path, rate, mask):
    np.savez(path, rv_rate=rate.astype(np.float32), mask=mask)
    return path


@pytest.mark.parametrize("make, needle", [
    (lambda p: _npz(p, np.full((2, 30, N), np.nan), np.ones((2, 30, N), bool)), "NaN/inf values where mask is True"),
    (lambda p: _npz(p, np.zeros((2, 30, 5)), np.ones((2, 30, 5), bool)), "5 segments, the benchmark's graph"),
    (lambda p: _npz(p, np.zeros((2, 2, N)), np.ones((2, 2, N), bool)), "2 steps per run"),
    (lambda p: _npz(p, np.full((2, 30, N), 3.0), np.ones((2, 30, N), bool)), "outside [0, 1]"),
    (lambda p: _npz(p, np.zeros((2, 30, N)), np.zeros((2, 30, N), bool)), "nothing to fit or score"),
    (lambda p: p.write_bytes(b"not numpy") and p, "not an .npz of arrays"),
])  # fmt: skip
def test_kernels_bad_data_is_one_line(tmp_path, capsys, make, needle):
    path = tmp_path / "d.npz"
    make(path)
    assert main(["--quick", "--only", "fit", "--data", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert needle in err[-1] and err[-1].startswith("python -m benchmarks.kernels: error: --data")
    assert not any("Traceback" in line for line in err)


def test_kernels_data_reads_a_float_mask_and_a_single_run(tmp_path, colorado_network):
    from benchmarks.kernels import ForecastData, load_forecast_data

    rate = np.random.default_rng(0).random((4, 40, N)).astype(np.float32)
    for name, r, m in (("float", rate, np.ones(rate.shape, np.float32)), ("one_run", rate[0], np.ones(rate.shape[1:], bool))):
        path = _npz(tmp_path / f"{name}.npz", r, m)
        data = load_forecast_data(str(path), True, colorado_network.graph)
        assert isinstance(data, ForecastData) and data.train_mask.dtype == np.bool_ and data.train_rate.ndim == 3
