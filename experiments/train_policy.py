"""``mtjax train policy``: the learned Stop/Go policy v2, trained through the PettingZoo environment.

Two stages, both through ``sumo_shell.envs.StopGoEnv`` (``observation="v2"``,
``stop="yield"``: a Go asks for a reservation as a served movement, a Stop
yields, so no choice can cause a collision):

1. **imitation** (``--imitation-episodes``): the agents act as the ``phase``
   rule would (``infos["phase_go"]``), and the Q-network is fitted to those
   choices (cross-entropy on its two outputs), so training starts from the rule;
2. **double DQN** (``--steps``): epsilon-greedy episodes with the injected
   reward (``delay``: minus the junction's delay, every vehicle, until the next
   decision; ``paper``: Wang et al.'s ``+-w``), replay and a target network.

Every ``--val-every`` episodes (and after imitation) the greedy policy plays a
validation episode (its own seed); the checkpoint kept is the one of least
average waiting there. Writes OUT.msgpack, OUT.json (config, command, curve,
wall time) and OUT.png.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from experiments.common import CliError, add_overwrite, compilation_cache
from experiments.outdir import claim_file, side_file_names
from experiments.progress import Progress
from experiments.validate import (COUNT, COUNT_OR_ZERO, RATE, RV_RATE, SEED, STEPS, last_episode_seed_problem,
                                  nonempty_text, number_list, one_name)

__all__ = ["PolicyTrainConfig", "train_policy", "add_arguments", "main"]

VALIDATION_SEED = 5000  # validation episodes run on seeds from here (no evaluation seed is this large)


@dataclass(frozen=True)
class PolicyTrainConfig:
    """Settings of one training run (SUMO steps are simulated seconds)."""

    scenarios: tuple[str, ...] = ("morning", "evening")
    rates: tuple[float, ...] = (0.6, 0.8)
    episode_steps: int = 600
    imitation_episodes: int = 4
    steps: int = 12000
    seed: int = 0
    reward: str = "delay"
    physics: str = "priority"
    hidden: tuple[int, ...] = (64, 64)
    learning_rate: float = 3e-4
    gamma: float = 0.9
    batch_size: int = 128
    target_period: int = 200
    epsilon: float = 0.05
    val_every: int = 4
    val_steps: int = 400


def _episode_settings(config: PolicyTrainConfig, k: int) -> tuple[str, float, int]:
    return config.scenarios[k % len(config.scenarios)], config.rates[(k // len(config.scenarios)) % len(config.rates)], config.seed * 1000 + k


def train_policy(net, config: PolicyTrainConfig, *, progress: bool = True) -> dict:
    """Trains the v2 policy; returns ``{"params", "dqn", "obs", "curve", "wall_s", ...}`` (the best validated)."""
    import jax
    import jax.numpy as jnp
    import optax

    from mtjax.intersection.dqn import DQNConfig, Transitions, make_dqn, replay_add, replay_init
    from mtjax.intersection.obs_v2 import V2Config, v2_dim
    from sumo_shell.envs import StopGoEnv, junction_delay_reward, paper_reward

    compilation_cache()
    reward_fn = junction_delay_reward if config.reward == "delay" else paper_reward
    obs_cfg = V2Config()
    dim = v2_dim(obs_cfg)
    dqn_cfg = DQNConfig(hidden=tuple(config.hidden), learning_rate=config.learning_rate, gamma=config.gamma,
                        batch_size=config.batch_size, target_period=config.target_period)  # fmt: skip
    dqn = make_dqn(dim, dqn_cfg)
    key = jax.random.PRNGKey(config.seed)
    key, k_init = jax.random.split(key)
    state = dqn.init(k_init)
    envs: dict = {}

    def env_for(scenario: str, rate: float, steps: int) -> StopGoEnv:
        if (scenario, rate, steps) not in envs:
            envs[(scenario, rate, steps)] = StopGoEnv(net, scenario=scenario, rv_rate=rate, episode_steps=steps,
                                                      physics=config.physics, reward_fn=reward_fn, observation="v2",
                                                      stop="yield")  # fmt: skip
        return envs[(scenario, rate, steps)]

    def validate(params) -> float:
        """Mean average waiting of the greedy policy over one validation episode per rate and scenario."""
        waits = []
        for i, scen in enumerate(config.scenarios):
            for j, rate in enumerate(config.rates):
                env = env_for(scen, rate, config.val_steps)
                obs, _ = env.reset(seed=VALIDATION_SEED + 10 * i + j)
                while env.agents:
                    acts = np.asarray(dqn.greedy(params, _stack(obs, env.agents, dim)))
                    obs, *_ = env.step(dict(zip(env.agents, acts.tolist())))
                waits.append(env.stats()["metrics"]["avg_waiting_s"])
        return float(np.mean(waits))

    curve: list[dict] = []
    t0 = time.perf_counter()
    total = config.imitation_episodes * config.episode_steps + config.steps
    try:
        with Progress(total, "training", enabled=progress) as bar:
            # 1. imitation of the phase rule
            xs, ys = [], []
            for k in range(config.imitation_episodes):
                scen, rate, seed = _episode_settings(config, k)
                env = env_for(scen, rate, config.episode_steps)
                obs, infos = env.reset(seed=seed)
                while env.agents:
                    xs.append(_stack(obs, env.agents, dim))
                    label = np.array([int(infos[a]["phase_go"]) for a in env.agents], np.int32)
                    ys.append(label)
                    obs, _, _, _, infos = env.step(dict(zip(env.agents, label.tolist())))
                bar.update((k + 1) * config.episode_steps, f"imitation episode {k}")
            done_steps = config.imitation_episodes * config.episode_steps
            if xs:
                x, y = np.concatenate(xs), np.concatenate(ys)
                tx = optax.adam(1e-3)
                opt = tx.init(state.params)

                @jax.jit
                def bc_step(params, opt, xb, yb):
                    def loss(p):
                        logits = dqn.network.apply(p, xb)
                        return optax.softmax_cross_entropy_with_integer_labels(logits, yb).mean()

                    val, grads = jax.value_and_grad(loss)(params)
                    updates, opt = tx.update(grads, opt, params)
                    return optax.apply_updates(params, updates), opt, val

                rng = np.random.default_rng(config.seed)
                params = state.params
                for epoch in range(30):
                    order = rng.permutation(len(y))
                    losses = []
                    for s in range(0, len(y), 256):
                        idx = order[s : s + 256]
                        params, opt, val = bc_step(params, opt, jnp.asarray(x[idx]), jnp.asarray(y[idx]))
                        losses.append(float(val))
                agree = float((np.asarray(dqn.greedy(params, jnp.asarray(x))) == y).mean())
                state = state._replace(params=params, target_params=params)
                curve.append({"stage": "imitation", "end_step": done_steps, "decisions": int(len(y)),
                              "go_share": round(float(y.mean()), 4), "bc_loss": round(float(np.mean(losses)), 5),
                              "agreement": round(agree, 4)})  # fmt: skip
            best_params, best_wait = state.params, validate(state.params)
            if curve:
                curve[-1]["val_waiting_s"] = round(best_wait, 3)
            else:
                curve.append({"stage": "init", "end_step": 0, "val_waiting_s": round(best_wait, 3)})
            bar.update(done_steps, f"imitation: validation waiting {best_wait:.2f} s")

            # 2. double DQN through the environment
            buffer = replay_init(50_000, dim)
            add = jax.jit(replay_add, donate_argnums=0)
            episode = 0
            while done_steps < total:
                scen, rate, seed = _episode_settings(config, config.imitation_episodes + episode)
                env = env_for(scen, rate, config.episode_steps)
                obs, _ = env.reset(seed=seed)
                rewards, losses = [], []
                while env.agents:
                    live = list(env.agents)
                    o = _stack(obs, live, dim)
                    key, k_act, k_train = jax.random.split(key, 3)
                    act = np.asarray(dqn.act(state.params, k_act, jnp.asarray(o), config.epsilon))
                    obs, rew, term, trunc, _ = env.step(dict(zip(live, act.tolist())))
                    still = set(env.agents)
                    nxt = np.stack([obs[a] if a in still else o[i] for i, a in enumerate(live)])
                    done = np.array([term[a] or trunc[a] for a in live], bool)
                    r = np.array([rew[a] for a in live], np.float32)
                    rewards.extend(r.tolist())
                    size = max(16, 1 << (len(live) - 1).bit_length())
                    pad = size - len(live)
                    batch = Transitions(*(np.concatenate([v, np.zeros((pad, *v.shape[1:]), v.dtype)]) for v in
                                          (o, act.astype(np.int32), r, nxt.astype(np.float32), done)))  # fmt: skip
                    buffer = add(buffer, batch, jnp.asarray(np.arange(size) < len(live)))
                    if int(buffer.size) >= config.batch_size:
                        state, info = dqn.train_step(state, buffer, k_train)
                        losses.append(float(info["loss"]))
                done_steps += config.episode_steps
                episode += 1
                row = {"stage": "dqn", "episode": episode, "scenario": scen, "rv_rate": rate, "end_step": done_steps,
                       "mean_reward": round(float(np.mean(rewards)), 5) if rewards else None,
                       "loss": round(float(np.mean(losses)), 6) if losses else None,
                       "avg_waiting_s": env.stats()["metrics"]["avg_waiting_s"]}  # fmt: skip
                if episode % config.val_every == 0 or done_steps >= total:
                    wait = validate(state.params)
                    row["val_waiting_s"] = round(wait, 3)
                    if wait < best_wait:
                        best_params, best_wait = state.params, wait
                        row["kept"] = True
                curve.append(row)
                bar.update(min(done_steps, total), f"episode {episode} reward {row['mean_reward']} val {row.get('val_waiting_s')}")
    finally:  # a failed episode must not leave libsumo's one simulation running
        for env in envs.values():
            env.close()
    dqn_steps = sum(config.episode_steps for c in curve if c.get("stage") == "dqn")  # whole episodes: --steps rounded up
    return {"params": best_params, "dqn": dqn_cfg, "obs": obs_cfg, "curve": curve, "best_val_waiting_s": round(best_wait, 3),
            "dqn_steps": dqn_steps,
            "wall_s": round(time.perf_counter() - t0, 1), "controlled_junctions": [j.id for j in next(iter(envs.values())).layout.controlled]}  # fmt: skip


def _stack(obs: dict, agents: list[str], dim: int) -> np.ndarray:
    return np.stack([obs[a] for a in agents]).astype(np.float32) if agents else np.zeros((0, dim), np.float32)


def curve_png(curve: list[dict], path: Path, title: str) -> Path:
    """Validation waiting and episode reward along training."""
    from experiments.figures import finish_training_figure, training_panels

    fig, axes = training_panels(2, 9)
    val = [(c["end_step"], c["val_waiting_s"]) for c in curve if c.get("val_waiting_s") is not None]
    if val:
        axes[0].plot(*zip(*val), marker="o")
    axes[0].set_title("validation avg waiting s (greedy)", fontsize=9)
    rew = [(c["end_step"], c["mean_reward"]) for c in curve if c.get("mean_reward") is not None]
    if rew:
        axes[1].plot(*zip(*rew), marker=".")
    axes[1].set_title("mean reward per decision (DQN episodes)", fontsize=9)
    return finish_training_figure(fig, axes, path, title)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from sumo_shell.physics import PHYSICS
    from sumo_shell.scenarios import TIMES_OF_DAY

    p.add_argument("--net", default="default", help="SUMO network (.net.xml[.gz]); default: the embedded city")
    p.add_argument("--scenarios", type=lambda s: tuple(one_name(tuple(TIMES_OF_DAY), what="scenario")(x) for x in s.split(",")),
                   default=("morning", "evening"), help="times of day cycled over episodes (default morning,evening)")  # fmt: skip
    p.add_argument("--rates", type=number_list(RV_RATE, unique=False), default=[0.6, 0.8],
                   help="RV rates cycled over episodes, a repeat weighing twice (default 0.6,0.8)")
    p.add_argument("--episode-steps", type=STEPS, default=600, help="SUMO steps per episode (default 600)")
    p.add_argument("--imitation-episodes", type=COUNT_OR_ZERO, default=4,
                   help="episodes of the phase rule's choices to imitate first (0: none; default 4)")  # fmt: skip
    p.add_argument("--steps", type=STEPS, default=12000, help="SUMO steps of DQN training after imitation (default 12000)")
    p.add_argument("--seed", type=SEED, default=0,
                   help="seed of init, exploration and episodes (episode k runs seed*1000+k, which must fit SUMO's "
                        "int; default 0)")
    p.add_argument("--reward", choices=("delay", "paper"), default="delay",
                   help="delay: minus the junction's delay (every vehicle) until the next decision; paper: +-w (default delay)")
    p.add_argument("--epsilon", type=RATE, default=0.05, help="exploration rate of the DQN episodes (default 0.05)")
    p.add_argument("--val-every", type=COUNT, default=4, help="validate (and keep the best) every N DQN episodes (default 4)")
    p.add_argument("--val-steps", type=STEPS, default=400, help="SUMO steps of each validation episode (default 400)")
    p.add_argument("--physics", default="priority", type=one_name(PHYSICS, what="--physics"), help="junction physics (default priority)")
    p.add_argument("--out", type=nonempty_text, default="results/policy_v2", help="checkpoint stem: OUT.msgpack, OUT.json, OUT.png (default %(default)s)")
    add_overwrite(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    from experiments.common import resolve_network
    from mtjax.intersection import checkpoint

    out = Path(args.out)
    for suffix in (".msgpack", ".json", ".png"):
        claim_file(out.with_suffix(suffix), overwrite=args.overwrite,
                   ours=side_file_names(out.with_suffix(".json"), "command", "mtjax train policy"))  # fmt: skip
    episodes = args.imitation_episodes + -(-args.steps // args.episode_steps)
    problem = last_episode_seed_problem(args.seed, episodes)
    if problem:
        raise CliError(problem)
    net = resolve_network(args.net)
    config = PolicyTrainConfig(scenarios=tuple(args.scenarios), rates=tuple(float(r) for r in args.rates),
                               episode_steps=args.episode_steps, imitation_episodes=args.imitation_episodes,
                               steps=args.steps, seed=args.seed, reward=args.reward, physics=args.physics,
                               epsilon=args.epsilon, val_every=args.val_every, val_steps=args.val_steps)  # fmt: skip
    result = train_policy(net, config, progress=not args.quiet)
    meta = {
        "command": "mtjax train policy " + " ".join(shlex.quote(a) for a in sys.argv[3:]),
        "train_config": asdict(config),
        "stop": "yield",
        "physics": config.physics,
        "net": str(net.path),
        "net_sha256": net.sha256,
        "controlled_junctions": result["controlled_junctions"],
        "best_val_waiting_s": result["best_val_waiting_s"],
        "dqn_steps_run": result["dqn_steps"],
        "wall_s": result["wall_s"],
        "machine_cpus": os.cpu_count(),
        "curve": result["curve"],
    }
    path = checkpoint.save(out, result["params"], result["dqn"], result["obs"], meta)
    png = curve_png(result["curve"], out.with_suffix(".png"), f"Stop/Go policy v2 on {Path(net.path).name}")
    rounded = f" (--steps {config.steps} in whole episodes of {config.episode_steps})" if result["dqn_steps"] != config.steps else ""
    print(f"trained    {config.imitation_episodes} imitation episodes + {result['dqn_steps']} DQN steps{rounded} "
          f"in {result['wall_s']:.0f} s")
    print(f"validation best average waiting {result['best_val_waiting_s']:.2f} s")
    print(f"checkpoint {path} (+ .msgpack), curve {png}")
    return 0
