"""The Stop/Go training loop learns something measurable on a tiny network, and its CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments.cli import main as cli
from experiments.train_intersection import TrainConfig, train
from mtjax.intersection import checkpoint as ckpt
from mtjax.intersection.dqn import QNetwork
from sumo_shell.network import load_network
from sumo_shell.scenarios import build_scenario, scenario_config
from sumo_shell.loop import run_loop
from sumo_shell.session import SessionConfig, SumoSession
from sumo_shell.stopgo import StopGoController
from sumo_shell.unsignalize import unsignalized
from tests.helpers_sumo import cross_and_t


def _mean_reward(unet, layout, params, hidden, built, epsilon, steps=300):
    ctrl = StopGoController(unet, layout, params, QNetwork(hidden=hidden), epsilon=epsilon, seed=5, learn=True)
    rewards = []

    def drain(k, counts, snap):
        tr = ctrl.drain_transitions()
        if tr is not None:
            rewards.extend(tr.reward.tolist())

    with SumoSession(SessionConfig(sumocfg=built.sumocfg, seed=5, lane_positions=True), unet) as s:
        run_loop(s, steps, ctrl, on_progress=drain, stop_when_empty=False)
    return float(np.mean(rewards)), ctrl.stats()


@pytest.mark.slow
def test_train__a_few_hundred_steps_beat_random(tmp_path):
    net = load_network(cross_and_t(tmp_path, "traffic_light"))
    cfg = TrainConfig(rv_rate=0.7, steps=900, episode_steps=300, warmup=200, eps_fraction=0.5, hidden=(32, 32), target_period=50)
    result = train(net, cfg, progress=False)
    curve = result["curve"]
    assert len(curve) == 3 and all(c["transitions"] > 0 for c in curve)
    unet, layout = unsignalized(net)
    built = build_scenario(unet, scenario_config("evening", spawn_rv_rate=0.7, seed=99), tmp_path / "eval", end_s=301)
    learned, _ = _mean_reward(unet, layout, result["params"], (32, 32), built, 0.0)
    random, _ = _mean_reward(unet, layout, result["params"], (32, 32), built, 1.0)
    assert learned > random + 0.05, (learned, random)


def test_train_cli__help_and_bad_input(capsys):
    assert cli(["train", "intersection", "--help"]) == 0
    assert "--rv-rate" in capsys.readouterr().out
    assert cli(["train", "intersection", "--steps", "0"]) == 2
    assert "--steps: must be an integer in [1, " in capsys.readouterr().err


def test_shipped_checkpoint_loads():
    from experiments.coordination import DEFAULT_CHECKPOINT

    cp = ckpt.load(DEFAULT_CHECKPOINT)
    meta = cp.meta
    assert meta["command"].startswith("mtjax train intersection") and meta["wall_s"] > 0
    assert len(meta["controlled_junctions"]) == 17 and meta["curve"]
    assert DEFAULT_CHECKPOINT.with_suffix(".png").exists()
    json.dumps(meta)  # plain JSON
