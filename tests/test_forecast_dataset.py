"""Dataset format: save/load, validation errors, run splits, target series."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from mtjax.forecast import dataset as fds


@pytest.fixture(scope="module")
def tiny() -> fds.ForecastDataset:
    return fds.tiny_synthetic_dataset(runs=4, steps=30)


def _arrays_equal(a: fds.ForecastDataset, b: fds.ForecastDataset) -> None:
    for f in dataclasses.fields(fds.ForecastDataset):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, np.ndarray):
            np.testing.assert_array_equal(va, vb, err_msg=f.name)
            assert va.dtype == vb.dtype, f.name
        else:
            assert va == vb, f.name


def test_dataset__save_load_round_trip(tiny, tmp_path):
    d = fds.save_dataset(tiny, tmp_path / "ds")
    meta = json.loads((d / "meta.json").read_text())
    assert meta["format"] == 1 and meta["steps"] == 30 and meta["seeds"] == [0, 1, 2, 3]
    assert set(meta) >= {"network", "network_sha256", "scenario", "features", "created_by"}
    _arrays_equal(tiny, fds.load_dataset(d, expect_sha256=tiny.network_sha256))


def test_dataset__save_replaces_atomically(tiny, tmp_path):
    d = tmp_path / "ds"
    fds.save_dataset(tiny.select_runs([0]), d)
    fds.save_dataset(tiny, d)
    assert fds.load_dataset(d).n_runs == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no temp or backup left


def test_dataset__load_errors_are_one_line(tiny, tmp_path):
    with pytest.raises(fds.DatasetError, match="not found"):
        fds.load_dataset(tmp_path / "nope")
    d = fds.save_dataset(tiny, tmp_path / "ds")
    with pytest.raises(fds.DatasetError, match="hash mismatch"):
        fds.load_dataset(d, expect_sha256="ab" * 32)
    (d / "meta.json").unlink()
    with pytest.raises(fds.DatasetError, match="lacks meta.json") as e:
        fds.load_dataset(d)
    assert "\n" not in str(e.value)


def test_dataset__load_rejects_nan_and_bad_shapes(tiny, tmp_path):
    d = fds.save_dataset(tiny, tmp_path / "ds")
    arrays = dict(np.load(d / "dataset.npz"))
    bad = dict(arrays, est_rv_rate=np.where(arrays["est_mask"], arrays["est_rv_rate"], np.nan))
    np.savez_compressed(d / "dataset.npz", **bad)
    with pytest.raises(fds.DatasetError, match="est_rv_rate holds .* NaN"):
        fds.load_dataset(d)
    bad = dict(arrays, true_count=arrays["true_count"][:, :-1])
    np.savez_compressed(d / "dataset.npz", **bad)
    with pytest.raises(fds.DatasetError, match="inconsistent shapes: true_count"):
        fds.load_dataset(d)
    bad = dict(arrays, length=arrays["length"][:-1])
    np.savez_compressed(d / "dataset.npz", **bad)
    with pytest.raises(fds.DatasetError, match="inconsistent shapes: length"):
        fds.load_dataset(d)


@pytest.mark.parametrize("name, value, message", [
    ("true_count", -3.0, "true_count holds .* values outside \\[0, inf\\]"),
    ("est_rv_rate", 5.0, "est_rv_rate holds .* values outside \\[0, 1"),
    ("mean_speed", -1.0, "mean_speed holds"),
])
def test_dataset__rejects_values_outside_their_physical_range(tiny, name, value, message):
    arr = getattr(tiny, name).copy()
    arr[0, 0, 0] = value
    with pytest.raises(fds.DatasetError, match=message):
        dataclasses.replace(tiny, **{name: arr})


def test_dataset__rejects_an_empty_dataset(tiny):
    with pytest.raises(fds.DatasetError, match="dataset is empty: 0 runs"):
        tiny.select_runs([])
    with pytest.raises(fds.DatasetError, match="dataset is empty: 4 runs x 0 steps"):
        tiny.slice_steps(0, 0)


@pytest.mark.parametrize("field, value, message", [
    ("steps", "abc", "steps must be an integer"),
    ("steps", None, "steps must be an integer"),
    ("seeds", 5, "seeds must be a list of integers"),
    ("seeds", ["a"], "seeds must be a list of integers"),
    ("features", "x", "features must be an object"),
])
def test_dataset__load_rejects_mistyped_meta_in_one_line(tiny, tmp_path, field, value, message):
    d = fds.save_dataset(tiny, tmp_path / "ds")
    meta = json.loads((d / "meta.json").read_text())
    (d / "meta.json").write_text(json.dumps(dict(meta, **{field: value})))
    with pytest.raises(fds.DatasetError, match=message) as e:
        fds.load_dataset(d)
    assert "\n" not in str(e.value)


def test_dataset__load_rejects_a_non_numeric_array(tiny, tmp_path):
    d = fds.save_dataset(tiny, tmp_path / "ds")
    arrays = dict(np.load(d / "dataset.npz"))
    np.savez_compressed(d / "dataset.npz", **dict(arrays, length=arrays["length"].astype(str)))
    with pytest.raises(fds.DatasetError, match="length must be numeric"):
        fds.load_dataset(d)


def test_dataset__construction_rejects_out_of_range_arcs(tiny):
    with pytest.raises(fds.DatasetError, match="arc endpoint"):
        dataclasses.replace(tiny, receivers=np.full_like(tiny.receivers, tiny.n_segments))


def test_split_by_run__paper_fractions_in_run_order():
    ds = fds.tiny_synthetic_dataset(runs=20, steps=5)
    split = fds.split_by_run(ds)
    assert split.mode == "by_run"
    assert [p.n_runs for p in split[:3]] == [14, 2, 4]
    assert split.train.seeds == tuple(range(14))
    assert split.val.seeds == (14, 15) and split.test.seeds == (16, 17, 18, 19)
    np.testing.assert_array_equal(split.test.est_rv_rate, ds.est_rv_rate[16:])


@pytest.mark.parametrize("runs,expected", [(3, [1, 1, 1]), (5, [3, 1, 1]), (10, [7, 1, 2])])
def test_split_by_run__small_run_counts_keep_every_part(runs, expected):
    ds = fds.tiny_synthetic_dataset(runs=runs, steps=5)
    assert [p.n_runs for p in fds.split_by_run(ds)[:3]] == expected


def test_split_by_run__fewer_than_three_runs_splits_time_contiguously():
    ds = fds.tiny_synthetic_dataset(runs=2, steps=100)
    split = fds.split_by_run(ds)
    assert split.mode == "by_time" and "by time" in split.description
    assert [p.n_steps for p in split[:3]] == [70, 10, 20]
    np.testing.assert_array_equal(
        np.concatenate([split.train.true_count, split.val.true_count, split.test.true_count], axis=1), ds.true_count)


def test_split_by_run__rejects_bad_fractions(tiny):
    with pytest.raises(fds.DatasetError, match="sum to 1"):
        fds.split_by_run(tiny, train=0.8, test=0.2, val=0.1)


def test_fill_forward__carries_last_value_and_zero_before_first():
    v = np.array([[[0.0, 5.0], [0.3, 0.0], [0.0, 0.0], [0.7, 2.0]]], np.float32)  # (1, T=4, E=2)
    m = np.array([[[False, True], [True, False], [False, False], [True, True]]])
    out = fds.fill_forward(v, m)
    np.testing.assert_allclose(out[0], [[0.0, 5.0], [0.3, 5.0], [0.3, 5.0], [0.7, 2.0]])


def test_target_series__selects_values_and_masks(tiny):
    s = fds.target_series(tiny, target="rv_rate", truth="est")
    np.testing.assert_array_equal(s.mask, tiny.est_mask)
    np.testing.assert_array_equal(s.inputs[s.mask], tiny.est_rv_rate[tiny.est_mask])
    s = fds.target_series(tiny, target="count", truth="true")
    assert s.mask.all()
    np.testing.assert_array_equal(s.inputs, tiny.true_count)
    s = fds.target_series(tiny, target="rv_rate", truth="true")
    np.testing.assert_array_equal(s.mask, tiny.true_mask)
    assert s.graph.n_segments == tiny.n_segments


def test_tiny_synthetic__is_deterministic_and_labelled():
    a, b = fds.tiny_synthetic_dataset(seed=3), fds.tiny_synthetic_dataset(seed=3)
    _arrays_equal(a, b)
    assert a.scenario == "tiny_synthetic"
    assert np.all((a.est_rv_rate >= 0) & (a.est_rv_rate <= 1))
    assert not np.any(a.est_mask & ~a.true_mask)


def test_file_sha256__matches_hashlib(tmp_path):
    import hashlib

    p = tmp_path / "f.bin"
    p.write_bytes(b"abc" * 1000)
    assert fds.file_sha256(p) == hashlib.sha256(b"abc" * 1000).hexdigest()
