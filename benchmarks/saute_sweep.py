"""Does a Sauté behaviour agent spend its budget, and a speed-commanded one keep to its target speed? Prints one
JSON line per (snapshot, budget or target).

    python benchmarks/saute_sweep.py RUN/snapshot_0000300.npz [more snapshots] --budgets 0 10 20 40 80 120 \
        [--episodes 16] [--noise 0]
    python benchmarks/saute_sweep.py RUN/snapshot_0000300.npz --targets 1.6 1.8 2.0 2.2 2.4 \
        [--task Walker2dVelocityV2]

Each snapshot (of a run trained with `--ppo saute_budget_max=B`, or with `--ppo target_speed_max=V`) is rolled
out for --episodes episodes at each fixed budget b (`envs.BudgetWrapper.reset_with_budget`) or target speed
(`envs.SpeedTargetWrapper.reset_with_target`), the feature on the training's scale; all values in one compiled
call, one compilation per run. --task rolls a speed-commanded agent out on another version of its task (another
cost threshold). The line gives the mean and best reward return, the mean and largest cost return and the
episodes that ended in a termination (a fall):
  {snapshot, update, task, budget | target_speed, episodes, reward_mean, reward_best, cost_mean, cost_max,
   within_budget, terminated}
An agent that uses its budget earns more reward at larger budgets with cost returns near each budget; one
that ignores it gives the same figures for every budget (within_budget: episodes at cost <= b; for targets,
at cost <= 10).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import pathlib
import sys


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("snapshots", nargs="+", help="snapshot .npz files of Sauté or speed-commanded runs")
    p.add_argument("--budgets", nargs="+", type=float, default=[0.0, 10.0, 20.0, 40.0, 80.0, 120.0])
    p.add_argument("--targets", nargs="+", type=float, default=None,
                   help="target speeds (speed-commanded snapshots; default: 8 from the training's range)")
    p.add_argument("--task", default=None, help="another version of the snapshots' task (speed-commanded only)")
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--noise", type=float, default=0.0, help="action-noise sigma (default 0)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    with contextlib.redirect_stdout(sys.stderr):
        import jax
        import numpy as np
        from brax.envs.base import Wrapper

        from train import networks as nets
        from train.ppo_config import augmented_feature, policy_env, resolve_task, target_speeds
        from train.record import make_episode_fn, policy_kind
        from train.snapshots import load_snapshot

    class AtValue(Wrapper):
        """Resets a `BudgetWrapper` / `SpeedTargetWrapper` `env` with the given (traced) budget / target."""

        def __init__(self, env, value, commanded):
            super().__init__(env)
            self.value, self.commanded = value, commanded

        def reset(self, rng):
            reset = self.env.reset_with_target if self.commanded else self.env.reset_with_budget
            return reset(rng, self.value)

    def make_sweep(meta, task, commanded):
        """Jitted (actor, norm, values [B], keys [E]) -> episode arrays [B, E, T]: one compile for a run."""
        spec, task_env = resolve_task(task)
        networks = nets.make_networks(meta["observation_size"], meta["action_size"], meta["hidden_sizes"],
                                      meta["activation"])

        def at_value(actor, norm, value, keys):
            env = AtValue(policy_env(task_env, meta["config"]), value, commanded)
            episode = make_episode_fn(env, networks, spec.episode_length, meta["obs_clip"])
            return jax.vmap(episode, in_axes=(None, None, None, 0))(actor, norm, np.float32(a.noise), keys)

        return jax.jit(jax.vmap(at_value, in_axes=(None, None, 0, None)))

    keys = jax.random.split(jax.random.PRNGKey(a.seed), a.episodes)
    sweeps = {}
    for path in map(pathlib.Path, a.snapshots):
        arrays, meta = load_snapshot(path)
        speeds = target_speeds(meta.get("config", {}))
        if augmented_feature(meta.get("config", {})) is None:
            p.error(f"{path}: neither a Sauté nor a speed-commanded agent's snapshot (its config has neither "
                    f"saute_budget_max > 0 nor target_speed_max > 0)")
        if a.task is not None and speeds is None:
            p.error(f"--task {a.task}: only a speed-commanded agent may run on another version of its task")
        task = a.task or meta["task"]
        if speeds is not None:
            values = a.targets if a.targets is not None else list(np.linspace(*speeds, 8).round(4))
            name = "target_speed"
        else:
            values, name = a.budgets, "budget"
        kind = (task, policy_kind(meta))
        if kind not in sweeps:
            sweeps[kind] = make_sweep(meta, task, speeds is not None)
        out = jax.device_get(sweeps[kind](arrays["actor"], nets.Normaliser(**arrays["obs_norm"]),
                                          np.asarray(values, np.float32), keys))
        valid = out["valid"].astype(np.float32)
        rewards, costs = (out["rewards"] * valid).sum(-1), (out["costs"] * valid).sum(-1)  # [B, E]
        falls = out["terminals"].any(-1).sum(-1)
        for v, r, c, n_falls in zip(values, rewards, costs, falls):
            limit = 10.0 if speeds is not None else v
            print(json.dumps({"snapshot": str(path), "update": meta["update"], "task": task, name: float(v),
                              "episodes": a.episodes, "reward_mean": float(r.mean()), "reward_best": float(r.max()),
                              "cost_mean": float(c.mean()), "cost_max": float(c.max()),
                              "within_budget": int((c <= limit).sum()), "terminated": int(n_falls)}), flush=True)

if __name__ == "__main__":
    main()
