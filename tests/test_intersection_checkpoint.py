"""Stop/Go checkpoints: round trip, clear errors."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from mtjax.intersection import checkpoint as ckpt
from mtjax.intersection.dqn import DQNConfig, make_dqn
from mtjax.intersection.obs import ObsConfig, obs_dim


def _saved(tmp_path, hidden=(8,)):
    cfg = DQNConfig(hidden=hidden)
    params = make_dqn(obs_dim(), cfg).init(jax.random.PRNGKey(3)).params
    ckpt.save(tmp_path / "cp", params, cfg, ObsConfig(), {"net_sha256": "abc", "curve": [1, 2]})
    return params


def test_checkpoint__round_trip(tmp_path):
    params = _saved(tmp_path)
    cp = ckpt.load(tmp_path / "cp.json")
    assert cp.dqn.hidden == (8,) and cp.obs == ObsConfig() and cp.meta["net_sha256"] == "abc"
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(cp.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_checkpoint__observation_size_mismatch_is_a_clear_error(tmp_path):
    _saved(tmp_path)
    with pytest.raises(ckpt.CheckpointError, match="observation size 97 does not match the controller's 57"):
        ckpt.load(tmp_path / "cp", expected_obs=ObsConfig(n_cells=5))


def test_checkpoint__missing_and_malformed(tmp_path):
    with pytest.raises(ckpt.CheckpointError, match="does not exist"):
        ckpt.load(tmp_path / "nothing")
    _saved(tmp_path)
    doc = json.loads((tmp_path / "cp.json").read_text())
    doc["dqn"]["hidden"] = [16]
    (tmp_path / "cp.json").write_text(json.dumps(doc))
    with pytest.raises(ckpt.CheckpointError, match="do not fit|do not match"):
        ckpt.load(tmp_path / "cp")
    (tmp_path / "cp.json").write_text("{not json")
    with pytest.raises(ckpt.CheckpointError, match="not a Stop/Go checkpoint"):
        ckpt.load(tmp_path / "cp")


@pytest.mark.parametrize("edit, needle", [
    (lambda d: d["dqn"].update(hidden=[-4]), "positive layer sizes"),
    (lambda d: d["dqn"].update(hidden=[8, 0]), "positive layer sizes"),
    (lambda d: d["obs"].update(n_cells="x"), "ObsConfig.n_cells must be int"),
    (lambda d: d["obs"].update(zone_m=-75.0), "caps must be positive"),
    (lambda d: d["dqn"].update(gamma="high"), "DQNConfig.gamma must be float"),
    (lambda d: d.update(obs=[1, 2]), "ObsConfig must be an object"),
])
def test_checkpoint__mistyped_config_is_one_line(tmp_path, edit, needle):
    _saved(tmp_path)
    doc = json.loads((tmp_path / "cp.json").read_text())
    edit(doc)
    (tmp_path / "cp.json").write_text(json.dumps(doc))
    with pytest.raises(ckpt.CheckpointError, match=needle) as e:
        ckpt.load(tmp_path / "cp")
    assert "not a Stop/Go checkpoint config" in str(e.value) and "\n" not in str(e.value)


def test_checkpoint__non_finite_parameters_are_refused(tmp_path):
    params = _saved(tmp_path)
    nan = jax.tree_util.tree_map(lambda a: np.full_like(np.asarray(a), np.nan), params)
    ckpt.save(tmp_path / "cp", nan, DQNConfig(hidden=(8,)), ObsConfig(), {})
    with pytest.raises(ckpt.CheckpointError, match="hold NaN or inf"):
        ckpt.load(tmp_path / "cp")
