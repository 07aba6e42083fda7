"""Does a Sauté behaviour agent spend its budget? Prints one JSON line per (snapshot, budget).

    python benchmarks/saute_sweep.py RUN/snapshot_0000300.npz [more snapshots] --budgets 0 10 20 40 80 120 \
        [--episodes 16] [--noise 0]

Each snapshot (of a run trained with `--ppo saute_budget_max=B`) is rolled out for --episodes episodes at each
fixed budget b (`envs.BudgetWrapper(task, b, b, scale=B)`: the feature the policy was trained on), and the
line gives the mean and best reward return and the mean and largest cost return:
  {snapshot, update, budget, episodes, reward_mean, reward_best, cost_mean, cost_max, within_budget}
An agent that uses its budget earns more reward at larger budgets with cost returns near each budget; one
that ignores it gives the same figures for every budget.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import pathlib
import sys


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("snapshots", nargs="+", help="snapshot .npz files of one Sauté run")
    p.add_argument("--budgets", nargs="+", type=float, default=[0.0, 10.0, 20.0, 40.0, 80.0, 120.0])
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--noise", type=float, default=0.0, help="action-noise sigma (default 0)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    with contextlib.redirect_stdout(sys.stderr):
        import jax
        import numpy as np

        from envs import BudgetWrapper
        from train import networks as nets
        from train.ppo_config import resolve_task
        from train.record import make_episode_fn
        from train.snapshots import load_snapshot

    for path in map(pathlib.Path, a.snapshots):
        arrays, meta = load_snapshot(path)
        cfg = meta.get("config", {})
        scale = float(cfg.get("saute_budget_max", 0.0))
        if scale <= 0:
            p.error(f"{path}: not a Sauté agent's snapshot (its config has no saute_budget_max > 0)")
        spec, task_env = resolve_task(meta["task"])
        networks = nets.make_networks(meta["observation_size"], meta["action_size"], meta["hidden_sizes"],
                                      meta["activation"])
        norm = nets.Normaliser(**arrays["obs_norm"])
        for b in a.budgets:
            env = BudgetWrapper(task_env, b, b, scale=scale)
            episode = make_episode_fn(env, networks, spec.episode_length, meta["obs_clip"])
            keys = jax.random.split(jax.random.PRNGKey(a.seed), a.episodes)
            out = jax.device_get(jax.jit(jax.vmap(episode, in_axes=(None, None, None, 0)))(
                arrays["actor"], norm, np.float32(a.noise), keys))
            valid = out["valid"].astype(np.float32)
            rewards = (out["rewards"] * valid).sum(1)
            costs = (out["costs"] * valid).sum(1)
            print(json.dumps({"snapshot": str(path), "update": meta["update"], "budget": b, "episodes": a.episodes,
                              "reward_mean": float(rewards.mean()), "reward_best": float(rewards.max()),
                              "cost_mean": float(costs.mean()), "cost_max": float(costs.max()),
                              "within_budget": int((costs <= b).sum())}), flush=True)


if __name__ == "__main__":
    main()
