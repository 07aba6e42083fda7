"""Does a Sauté behaviour agent spend its budget? Prints one JSON line per (snapshot, budget).

    python benchmarks/saute_sweep.py RUN/snapshot_0000300.npz [more snapshots] --budgets 0 10 20 40 80 120 \
        [--episodes 16] [--noise 0]

Each snapshot (of a run trained with `--ppo saute_budget_max=B`) is rolled out for --episodes episodes at each
fixed budget b (`envs.BudgetWrapper.reset_with_budget`, the feature on the training's scale B; all budgets in
one compiled call, one compilation per run), and the line gives the mean and best reward return and the mean
and largest cost return:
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
        from brax.envs.base import Wrapper

        from envs import BudgetWrapper
        from train import networks as nets
        from train.ppo_config import resolve_task, saute_budgets
        from train.record import make_episode_fn, policy_kind
        from train.snapshots import load_snapshot

    class AtBudget(Wrapper):
        """Resets `BudgetWrapper` `env` with the given (traced) budget."""

        def __init__(self, env, budget):
            super().__init__(env)
            self.budget = budget

        def reset(self, rng):
            return self.env.reset_with_budget(rng, self.budget)

    def make_sweep(meta, scale):
        """Jitted (actor, norm, budgets [B], keys [E]) -> episode arrays [B, E, T]: one compile for a run."""
        spec, task_env = resolve_task(meta["task"])
        networks = nets.make_networks(meta["observation_size"], meta["action_size"], meta["hidden_sizes"],
                                      meta["activation"])

        def at_budget(actor, norm, budget, keys):
            env = AtBudget(BudgetWrapper(task_env, 0.0, scale), budget)
            episode = make_episode_fn(env, networks, spec.episode_length, meta["obs_clip"])
            return jax.vmap(episode, in_axes=(None, None, None, 0))(actor, norm, np.float32(a.noise), keys)

        return jax.jit(jax.vmap(at_budget, in_axes=(None, None, 0, None)))

    budgets = np.asarray(a.budgets, np.float32)
    keys = jax.random.split(jax.random.PRNGKey(a.seed), a.episodes)
    sweeps = {}
    for path in map(pathlib.Path, a.snapshots):
        arrays, meta = load_snapshot(path)
        saute = saute_budgets(meta.get("config", {}))
        if saute is None:
            p.error(f"{path}: not a Sauté agent's snapshot (its config has no saute_budget_max > 0)")
        kind = (meta["task"], policy_kind(meta))
        if kind not in sweeps:
            sweeps[kind] = make_sweep(meta, saute[1])
        out = jax.device_get(sweeps[kind](arrays["actor"], nets.Normaliser(**arrays["obs_norm"]), budgets, keys))
        valid = out["valid"].astype(np.float32)
        rewards, costs = (out["rewards"] * valid).sum(-1), (out["costs"] * valid).sum(-1)  # [B, E]
        for b, r, c in zip(a.budgets, rewards, costs):
            print(json.dumps({"snapshot": str(path), "update": meta["update"], "budget": b, "episodes": a.episodes,
                              "reward_mean": float(r.mean()), "reward_best": float(r.max()),
                              "cost_mean": float(c.mean()), "cost_max": float(c.max()),
                              "within_budget": int((c <= b).sum())}), flush=True)

if __name__ == "__main__":
    main()
