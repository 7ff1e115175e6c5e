"""Example: fit a one-parameter rule policy through ``sumo_shell.envs.StopGoEnv`` (PettingZoo).

The rule: an RV asks to Go when its own direction's average wait is at least
``theta`` times the longest wait of the other directions (from the policy's
observation vector), and stops otherwise. Training is a grid search: every
``theta`` plays ``--episodes`` episodes on training seeds, the best mean
episode reward wins; then the chosen rule and a random policy play the same
held-out seed. Everything goes through the environment's API, as any
PettingZoo training loop would.

    python -m experiments.env_example --steps 300 --episodes 2
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from experiments.validate import COUNT, SEED, STEPS, Number, OneLineParser, number_list

THETA = Number(False, 0.0, 1e6)  # a wait ratio

__all__ = ["rule_policy", "play", "main"]


def rule_policy(theta: float):
    """``obs -> action``: Go when the ego direction's wait ``obs[1]`` >= ``theta`` x the others' longest wait."""

    def act(obs: np.ndarray) -> int:
        others = obs[3:16:2]  # w_k of the 7 other directions (slots 1..7; the layout of mtjax.intersection.obs)
        return int(obs[1] >= theta * float(others.max()))

    return act


def play(env, policy, seed: int) -> dict:
    """One episode; returns its total reward, decisions and the run's average waiting time."""
    obs, _ = env.reset(seed=seed)
    total, decisions = 0.0, 0
    while env.agents:
        actions = {a: policy(obs[a]) for a in env.agents}
        decisions += len(actions)
        obs, rewards, _, _, _ = env.step(actions)
        total += sum(rewards.values())
    metrics = env.stats()["metrics"]
    return {"reward": total, "decisions": decisions, "avg_waiting_s": metrics["avg_waiting_s"], "collisions": metrics["collisions"]}


def main(argv: list[str] | None = None) -> int:
    p = OneLineParser(prog="python -m experiments.env_example", description=__doc__.split("\n\n")[0],
                      formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--net", default=None, help="SUMO network (.net.xml[.gz]); default: the embedded city")
    p.add_argument("--steps", type=STEPS, default=300, help="SUMO steps per episode (default 300)")
    p.add_argument("--episodes", type=COUNT, default=2, help="training episodes per theta (default 2)")
    p.add_argument("--thetas", type=number_list(THETA), default=[0.0, 0.5, 1.0, 2.0],
                   help="candidate thetas, comma-separated (default 0,0.5,1,2)")  # fmt: skip
    p.add_argument("--seed", type=SEED, default=0, help="first training seed; the held-out seed is seed + 1000 (default 0)")
    p.add_argument("--physics", choices=("priority", "allgreen"), default="priority", help="junction physics (default priority)")
    args = p.parse_args(argv)
    from sumo_shell.envs import StopGoEnv, junction_delay_reward
    from sumo_shell.network import NetworkError

    try:
        env = StopGoEnv(args.net, episode_steps=args.steps, physics=args.physics, reward_fn=junction_delay_reward)
    except NetworkError as exc:
        p.error(f"--net: {exc}")
    t0 = time.perf_counter()
    scores = {}
    for theta in args.thetas:
        runs = [play(env, rule_policy(theta), args.seed + e) for e in range(args.episodes)]
        scores[theta] = float(np.mean([r["reward"] for r in runs]))
        print(f"theta {theta:<5g} mean episode reward {scores[theta]:9.2f}  avg waiting {np.mean([r['avg_waiting_s'] for r in runs]):6.2f} s"
              f"  ({time.perf_counter() - t0:.0f} s)", flush=True)  # fmt: skip
    best = max(scores, key=scores.get)
    held_out = args.seed + 1000
    rng = np.random.default_rng(held_out)
    rule = play(env, rule_policy(best), held_out)
    rand = play(env, lambda obs: int(rng.integers(2)), held_out)
    env.close()
    print(f"chosen theta {best:g}; held-out seed {held_out}:")
    for name, r in (("rule", rule), ("random", rand)):
        print(f"  {name:<7} reward {r['reward']:9.2f}  avg waiting {r['avg_waiting_s']:6.2f} s  decisions {r['decisions']}  collisions {r['collisions']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
