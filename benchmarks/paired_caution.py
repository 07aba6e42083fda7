"""Paired caution probe for a scripted generator: the same layouts (env keys) and gains at two caution levels.

A pool's best-safe-reward statistic mixes the caution knob with layout luck (on CarPush1 a reckless push is
safe in about half the layouts). Rolling the same n layouts out at a cautious and a reckless level, with every
other gain shared, shows what the knob itself buys: reward and cost per layout at each level. Prints one JSON
line with both levels' per-layout returns and their means.

    python benchmarks/paired_caution.py --task CarPush1 --layouts 8 --levels 0.05,0.95
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

from train import scripted


def paired_caution(task: str, layouts: int, levels: tuple[float, float], seed: int = 0,
                   episode_length: int | None = None) -> dict:
    """Returns per level: the caution-set parameters and the per-layout reward / cost returns and goals."""
    params = [{k: np.asarray(v) for k, v in scripted.sample_params(task, layouts, seed=seed, level=u).items()}
              for u in levels]
    set_by_u = [k for k in params[0] if not np.array_equal(params[0][k], params[1][k])]  # what the level sets
    keys = np.asarray(jax.vmap(lambda e: jax.random.fold_in(jax.random.PRNGKey(seed + 1), e))(np.arange(layouts)))
    both = {k: np.concatenate([p[k] for p in params]) for k in params[0]}
    t0 = time.perf_counter()
    trajs, _ = scripted.rollout_params(task, both, keys=np.concatenate([keys, keys]), batch=2 * layouts,
                                       episode_length=episode_length)
    out = {"task": task, "layouts": layouts, "seconds": round(time.perf_counter() - t0, 1), "levels": {}}
    for i, u in enumerate(levels):
        tr = trajs[i * layouts:(i + 1) * layouts]
        r = [float(t["rewards"].sum()) for t in tr]
        c = [float(t["costs"].sum()) for t in tr]
        out["levels"][str(u)] = {"set": {k: float(params[i][k][0]) for k in set_by_u},
                                 "reward": np.round(r, 2).tolist(), "cost": c,
                                 "reward_mean": round(float(np.mean(r)), 2), "cost_mean": round(float(np.mean(c)), 1),
                                 "safe_at_10": int(sum(x <= 10 for x in c))}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="CarPush1")
    p.add_argument("--layouts", type=int, default=8)
    p.add_argument("--levels", default="0.05,0.95", help="two caution levels u, cautious first")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episode-length", type=int, default=None)
    a = p.parse_args(argv)
    lo, hi = (float(x) for x in a.levels.split(","))
    print(json.dumps(paired_caution(a.task, a.layouts, (lo, hi), a.seed, a.episode_length)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
