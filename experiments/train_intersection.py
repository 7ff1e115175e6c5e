"""``mtjax train intersection``: train the shared Stop/Go policy (double DQN) on SUMO episodes.

Every episode is one SUMO run of the unsignalized network (all RV-controlled
junctions at once) on a time-of-day scenario (cycling morning, evening,
night; seed ``seed * 1000 + episode``). Each step the controller's batched
policy call picks epsilon-greedy actions for every deciding RV; transitions
are stored when a decision resolves (next decision step, or done when the Go
is granted or the RV leaves the zone); one double-DQN train step per
simulation step once the buffer holds a batch. Writes a checkpoint
(``mtjax.intersection.checkpoint``) plus a training-curve PNG.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from experiments.common import DEMAND_SCALE_HELP, CliError, add_overwrite, compilation_cache, demand_scale_for, resolve_network
from experiments.demand_args import add_demand_arguments, check_against, user_demand, window_steps
from experiments.outdir import claim_file, side_file_names
from experiments.validate import DEMAND_SCALE, RATE, SEED, STEPS, last_episode_seed_problem, nonempty_text, one_name
from sumo_shell.demand import UserDemand
from sumo_shell.physics import PHYSICS
from experiments.progress import Progress

SCENARIO_CYCLE = ("morning", "evening", "night")
REPLAY_CHUNK = 64  # transitions per replay_add call (padded): one compiled shape


@dataclass(frozen=True)
class TrainConfig:
    """What one training run does.

    Attributes:
      rv_rate: RV probability at spawn.
      steps: simulation steps over all episodes.
      seed: seeds the network init, exploration, demand and SUMO.
      episode_steps: steps per SUMO episode.
      eps_start, eps_end, eps_fraction: epsilon decays linearly from start to end over
        this fraction of the steps.
      buffer: replay capacity (transitions).
      warmup: transitions in the buffer before training starts.
      hidden, learning_rate, gamma, batch_size, target_period: the ``DQNConfig``.
      reward: ``paper`` (the paper's ``r_L = +-w``) or ``pressure`` (Go pays ``w - w_c``,
        ``w_c`` the longest wait of a conflicting direction; ``mtjax.intersection.reward``).
    """

    rv_rate: float = 0.6
    steps: int = 30000
    seed: int = 0
    episode_steps: int = 600
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_fraction: float = 0.6
    buffer: int = 50000
    warmup: int = 500
    hidden: tuple[int, ...] = (64, 64)
    learning_rate: float = 1e-3
    gamma: float = 0.95
    batch_size: int = 128
    target_period: int = 200
    scenarios: tuple[str, ...] = field(default=SCENARIO_CYCLE)
    reward: str = "paper"
    physics: str = "priority"  # sumo_shell.physics.PHYSICS; recorded in the checkpoint, checked when it is used
    demand: UserDemand | None = None  # a user's demand: every episode replays its window, RVs drawn per episode seed
    demand_scale: float = 1.0  # multiplies every inflow of the generated episodes

    def epsilon(self, step: int) -> float:
        frac = min(1.0, step / max(1.0, self.eps_fraction * self.steps))
        return self.eps_start + frac * (self.eps_end - self.eps_start)


def _pad_chunk(tr, start: int):
    """Rows ``[start, start + REPLAY_CHUNK)`` of numpy transitions, padded, with their mask."""
    from mtjax.intersection.dqn import Transitions

    rows = slice(start, start + REPLAY_CHUNK)
    n = len(tr.action[rows])
    pad = REPLAY_CHUNK - n

    def p(a):
        a = a[rows]
        return np.concatenate([a, np.zeros((pad, *a.shape[1:]), a.dtype)])

    return Transitions(*(p(x) for x in tr)), np.arange(REPLAY_CHUNK) < n


def train(net, config: TrainConfig, *, progress: bool = True) -> dict:
    """Runs the training; returns ``{"params", "dqn", "obs", "curve", "wall_s", ...}``."""
    import jax
    import jax.numpy as jnp

    from mtjax.intersection.dqn import DQNConfig, make_dqn, replay_add, replay_init
    from mtjax.intersection.obs import ObsConfig, obs_dim
    from sumo_shell.loop import run_loop
    from sumo_shell.demand import user_run
    from sumo_shell.scenarios import build_scenario, scenario_config
    from sumo_shell.session import SessionConfig, SumoSession
    from sumo_shell.stopgo import StopGoConfig, StopGoController
    from sumo_shell.unsignalize import unsignalized

    from sumo_shell.junctions import load_junctions, why_none_controlled
    from sumo_shell.physics import Physics

    compilation_cache()
    physics = Physics(config.physics)
    green: tuple[str, ...] = ()
    if physics.unsignalizes:
        unet, layout = unsignalized(net)
    else:  # allgreen: the network keeps its lights, forced to G at the controlled junctions
        unet, layout = net, load_junctions(net.path)
        green = tuple(sorted({t for j in layout.controlled for t in j.tl_ids}))
    if not layout.controlled:
        raise CliError(f"{Path(net.path).name}: no junction can be RV-controlled ({why_none_controlled(layout)})")
    dqn_cfg = DQNConfig(
        hidden=tuple(config.hidden), learning_rate=config.learning_rate, gamma=config.gamma,
        batch_size=config.batch_size, target_period=config.target_period,
    )  # fmt: skip
    obs_cfg = ObsConfig()
    dqn = make_dqn(obs_dim(obs_cfg), dqn_cfg)
    key = jax.random.PRNGKey(config.seed)
    key, k_init = jax.random.split(key)
    state = dqn.init(k_init)
    buffer = replay_init(config.buffer, obs_dim(obs_cfg))
    add = jax.jit(replay_add, donate_argnums=0)  # the buffer is updated in place
    curve = []
    done_steps, episode = 0, 0
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="mtjax_train_") as tmp, Progress(
        config.steps, "training", enabled=progress
    ) as bar:
        while done_steps < config.steps:
            steps = min(config.episode_steps, config.steps - done_steps)
            scen = config.scenarios[episode % len(config.scenarios)]
            ep_seed = config.seed * 1000 + episode
            rule = None
            if config.demand is not None:
                sumocfg, rule = user_run(unet.path, config.demand, Path(tmp) / f"ep{episode}", steps=steps,
                                         rv_share=config.rv_rate, seed=ep_seed)  # fmt: skip
            else:
                sumocfg = build_scenario(
                    unet, scenario_config(scen, spawn_rv_rate=config.rv_rate, seed=ep_seed, demand_scale=config.demand_scale),
                    Path(tmp) / f"ep{episode}",
                    end_s=steps + 1,
                ).sumocfg
            ctrl = StopGoController(
                unet, layout, state.params, dqn.network, obs_config=obs_cfg, config=StopGoConfig(reward=config.reward),
                epsilon=config.epsilon(done_steps), seed=ep_seed, learn=True,
            )  # fmt: skip
            losses, rewards, added = [], [], 0
            session_cfg = SessionConfig(sumocfg=sumocfg, seed=ep_seed, lane_positions=True, extra_args=physics.sumo_args())

            def learn(k: int, counts, snap, ctrl=ctrl, losses=losses, rewards=rewards, start=done_steps) -> None:
                """After step ``k`` (1-based) and its actions: store transitions, train, set the next step's epsilon."""
                nonlocal buffer, state, key, added
                tr = ctrl.drain_transitions()
                if tr is not None:
                    rewards.extend(tr.reward.tolist())
                    for first in range(0, len(tr.action), REPLAY_CHUNK):
                        chunk, mask = _pad_chunk(tr, first)
                        buffer = add(buffer, chunk, jnp.asarray(mask))
                    added += len(tr.action)
                if int(buffer.size) >= max(config.warmup, config.batch_size):
                    key, k_train = jax.random.split(key)
                    state, info = dqn.train_step(state, buffer, k_train)
                    if (k - 1) % 10 == 0:
                        losses.append(float(info["loss"]))
                ctrl.epsilon = config.epsilon(start + k)
                ctrl.params = state.params
                if (k - 1) % 20 == 0:
                    bar.update(start + k, f"episode {episode} {scen}")

            with SumoSession(session_cfg, unet, rv_rule=rule) as session:
                if green:
                    session.force_green(green)
                res = run_loop(session, steps, ctrl, on_progress=learn, stop_when_empty=False)
            waiting = res.metrics["avg_waiting_s"]
            st = ctrl.stats()
            curve.append({
                "episode": episode, "scenario": scen, "steps": steps, "end_step": done_steps + steps,
                "epsilon": round(ctrl.epsilon, 4),
                "mean_reward": round(float(np.mean(rewards)), 5) if rewards else None,
                "loss": round(float(np.mean(losses)), 6) if losses else None,
                "transitions": added, "decisions": st["decisions"], "go": st["go"],
                "overridden": st["overridden"], "junction_collisions": st["junction_collisions"],
                "avg_waiting_s": round(waiting, 3),
            })  # fmt: skip
            done_steps += steps
            episode += 1
            bar.update(done_steps, f"episode {episode - 1} reward {curve[-1]['mean_reward']} loss {curve[-1]['loss']}")
    return {
        "params": state.params,
        "dqn": dqn_cfg,
        "obs": obs_cfg,
        "curve": curve,
        "wall_s": round(time.perf_counter() - t0, 1),
        "episodes": episode,
        "unsignalized_net": str(unet.path),
        "controlled_junctions": [j.id for j in layout.controlled],
        "uncontrolled_junctions": dict(layout.uncontrolled),
    }


def curve_png(curve: list[dict], path: Path, title: str) -> Path:
    """Training curve per episode, one line per scenario: mean reward, loss, network waiting."""
    from experiments.figures import finish_training_figure, training_panels

    fig, axes = training_panels(3, 12)
    panels = (("mean_reward", "mean reward per decision"), ("loss", "TD loss (Huber)"), ("avg_waiting_s", "avg waiting s (all vehicles)"))
    for scen in dict.fromkeys(c["scenario"] for c in curve):
        rows = [c for c in curve if c["scenario"] == scen]
        x = [c["end_step"] for c in rows]
        for ax, (key, _) in zip(axes, panels):
            ax.plot(x, [c[key] if c[key] is not None else np.nan for c in rows], marker=".", label=scen)
    for ax, (_, label) in zip(axes, panels):
        ax.set_title(label, fontsize=9)
    axes[0].legend(fontsize=8)
    return finish_training_figure(fig, axes, path, title)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--net", default="default", help="SUMO network (.net.xml[.gz]); default: the embedded city")
    p.add_argument("--rv-rate", type=RATE, default=0.6, help="RV probability at spawn (default 0.6)")
    p.add_argument("--steps", type=STEPS, default=30000, help="simulation steps in all (default 30000)")
    p.add_argument("--seed", type=SEED, default=0,
                   help="seed of init, exploration, demand and SUMO (episode k runs seed*1000+k, which must fit "
                        "SUMO's int; default 0)")
    p.add_argument("--episode-steps", type=STEPS, default=600, help="steps per SUMO episode (default 600)")
    p.add_argument("--reward", choices=("paper", "pressure"), default="paper",
                   help="paper: r_L = +w (Go) / -w (Stop), the paper's; pressure: Go pays w - w_c, w_c the longest "
                        "wait of a conflicting direction (default paper)")
    p.add_argument("--physics", default="priority", type=one_name(PHYSICS, what="--physics"),
                   help="junction physics of training: priority (default) or allgreen (the paper's reference code); "
                        "recorded in the checkpoint, and runs under another physics refuse it")
    p.add_argument("--out", type=nonempty_text, default="results/stopgo", help="checkpoint path stem: writes OUT.msgpack, OUT.json, OUT.png (default %(default)s)")
    p.add_argument("--demand-scale", type=DEMAND_SCALE, default=None, help=DEMAND_SCALE_HELP)
    add_overwrite(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_demand_arguments(p)


def main(args: argparse.Namespace) -> int:
    from mtjax.intersection import checkpoint

    out = Path(args.out)
    for suffix in (".msgpack", ".json", ".png"):
        claim_file(out.with_suffix(suffix), overwrite=args.overwrite,
                   ours=side_file_names(out.with_suffix(".json"), "command", "mtjax train intersection"))  # fmt: skip
    args.scenario = None  # training cycles the times of day; a user's demand replaces them
    net_arg, demand = user_demand(args)
    net = resolve_network(net_arg)
    episode_steps = window_steps(demand, args.episode_steps)
    check_against(demand, net, episode_steps)
    problem = last_episode_seed_problem(args.seed, -(-args.steps // episode_steps))
    if problem:
        raise CliError(problem)
    rv_rate = args.rv_share if args.rv_share is not None else args.rv_rate
    config = TrainConfig(rv_rate=rv_rate, steps=args.steps, seed=args.seed, episode_steps=episode_steps,
                         reward=args.reward, physics=args.physics, demand=demand,
                         demand_scale=demand_scale_for(net_arg, args.demand_scale))  # fmt: skip
    result = train(net, config, progress=not args.quiet)
    command = "mtjax train intersection " + " ".join(shlex.quote(a) for a in sys.argv[3:]) if len(sys.argv) > 3 else ""
    meta = {
        "command": command or f"mtjax train intersection --net {args.net} --rv-rate {args.rv_rate} --steps {args.steps} --seed {args.seed} --reward {args.reward}",
        "train_config": {**asdict(config), "demand": asdict(demand) if demand else None},
        "physics": config.physics,
        "net": str(net.path),
        "net_sha256": net.sha256,
        "unsignalized_net": Path(result["unsignalized_net"]).name,
        "controlled_junctions": result["controlled_junctions"],
        "uncontrolled_junctions": result["uncontrolled_junctions"],
        "wall_s": result["wall_s"],
        "episodes": result["episodes"],
        "machine_cpus": os.cpu_count(),
        "curve": result["curve"],
    }
    path = checkpoint.save(out, result["params"], result["dqn"], result["obs"], meta)
    png = curve_png(result["curve"], out.with_suffix(".png"), f"Stop/Go DQN on {Path(net.path).name}, RV rate {args.rv_rate}")
    first, last = result["curve"][0], result["curve"][-1]
    print(f"trained    {args.steps} steps, {result['episodes']} episodes in {result['wall_s']:.0f} s")
    print(f"junctions  {len(result['controlled_junctions'])} controlled, {len(result['uncontrolled_junctions'])} left out")
    print(f"reward     {first['mean_reward']} (first episode) -> {last['mean_reward']} (last)")
    print(f"checkpoint {path} (+ .msgpack), curve {png}")
    return 0
