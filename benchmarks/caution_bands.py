"""Where the reward gain of a scripted pool comes from: its episodes by caution level and cost band.

The quality bar's reward gain compares two maxima, the best reward return at cost <= 80 and at cost <= 10
(`train.dataset_card`). For a scripted pool (rows of `benchmarks/pool_returns.py`, or any results row with
`per_episode` {reward, cost, u}) this splits the episodes by the caution level `u` they were drawn with and by
cost band (<= lo, lo..hi, > hi) and prints, per caution band, the count, mean and best reward in each cost
band, and the "within-level gain": the best at lo < cost <= hi minus the best at cost <= lo among episodes of
the same caution. It also lists the top episodes of each cost band. On the Car navigation tasks it shows that
within one caution level the episodes that paid cost earn no more than those that did not (the cost is
layout luck, not a price paid for reward), and that the best episode at cost <= lo is a reckless one that
met no hazard.

    python benchmarks/caution_bands.py benchmarks/results/cpu-2core-20261225b-cargoal1-scripted512.jsonl
    python benchmarks/caution_bands.py FILE --task CarPush1 --edges 0 0.3 0.6 0.85 1 --top 5

One JSON line per row (and task).
"""

from __future__ import annotations

import argparse
import json
from typing import Sequence

import numpy as np

from train.dataset_card import best_safe_rewards


def _summary(r: np.ndarray) -> dict:
    return {"n": int(r.size), "mean": float(r.mean()) if r.size else None,
            "max": float(r.max()) if r.size else None}


def _cost_bands(c: np.ndarray, lo: float, hi: float) -> dict:
    return {f"<={lo:g}": c <= lo, f"{lo:g}-{hi:g}": (c > lo) & (c <= hi), f">{hi:g}": c > hi}


def caution_bands(reward, cost, u, *, edges: Sequence[float] = (0.0, 0.3, 0.6, 0.85, 1.0), lo: float = 10.0,
                  hi: float = 80.0, top: int = 5) -> dict:
    """The table of the module doc for per-episode `reward`, `cost` and caution level `u` (same length).

    Caution bands are [edges[i], edges[i+1]), the last one closed; `top` episodes (reward, cost, u) per cost
    band, best first."""
    r, c, u = (np.asarray(x, np.float64) for x in (reward, cost, u))
    if not r.shape == c.shape == u.shape or r.ndim != 1:
        raise ValueError(f"reward, cost and u must be 1-D of one length, got {r.shape}, {c.shape}, {u.shape}")
    e = np.asarray(edges, np.float64)
    if e.ndim != 1 or e.size < 2 or np.any(np.diff(e) <= 0):
        raise ValueError(f"edges must be at least two increasing numbers, got {list(edges)}")
    if not lo < hi:
        raise ValueError(f"lo must be below hi, got lo={lo}, hi={hi}")
    cost_masks = _cost_bands(c, lo, hi)
    low, mid, _ = cost_masks
    bands = []
    for i, (a, b) in enumerate(zip(e[:-1], e[1:])):
        m = (u >= a) & ((u <= b) if i == len(e) - 2 else (u < b))
        row = {"u": [float(a), float(b)], **{k: _summary(r[m & cm]) for k, cm in cost_masks.items()}}
        best_lo, best_mid = row[low]["max"], row[mid]["max"]
        row["within_level_gain"] = None if best_lo is None or best_mid is None else best_mid - best_lo
        bands.append(row)
    tops = {}
    for k, cm in cost_masks.items():
        idx = np.flatnonzero(cm)[np.argsort(-r[cm], kind="stable")][:top]
        tops[k] = [[float(r[i]), float(c[i]), float(u[i])] for i in idx]
    return {"episodes": int(r.size), "bands": bands, "top": tops, "best_safe": best_safe_rewards(r, c, (lo, hi))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("results", help="a .jsonl results file whose rows have per_episode {reward, cost, u}")
    p.add_argument("--task", default=None, help="only the rows of this task")
    p.add_argument("--edges", type=float, nargs="+", default=[0.0, 0.3, 0.6, 0.85, 1.0])
    p.add_argument("--lo", type=float, default=10.0)
    p.add_argument("--hi", type=float, default=80.0)
    p.add_argument("--top", type=int, default=5)
    a = p.parse_args(argv)
    with open(a.results) as f:
        rows = [json.loads(line) for line in f if line.strip()]
    found = 0
    for row in rows:
        ep = row.get("per_episode")
        if ep is None or (a.task is not None and row.get("task") != a.task):
            continue
        missing = [k for k in ("reward", "cost", "u") if k not in ep]
        if missing:
            raise SystemExit(f"{a.results}: the per_episode of task {row.get('task')!r} lacks {missing}")
        found += 1
        out = caution_bands(ep["reward"], ep["cost"], ep["u"], edges=a.edges, lo=a.lo, hi=a.hi, top=a.top)
        print(json.dumps({"task": row.get("task"), "file": row.get("file"), **out}))
    if not found:
        raise SystemExit(f"{a.results}: no row with per_episode" + (f" for task {a.task!r}" if a.task else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
