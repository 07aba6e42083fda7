"""The quality bar of a scripted recording predicted from its pool's episode returns alone (no trajectories).

`train.scripted.record_scripted` chooses the episodes it writes by their (cost, reward) returns only, so
`train.scripted.stats_from_pool_returns` gives the bar `copdt stats` would print for the file from the
per-episode returns a results file stores (rows written by `benchmarks/pool_returns.py`; up to the float16
rounding of the written rewards;
`tests/test_scripted.py` checks it against a written file). Used where a card call rolled a pool out but ran
out of time before writing the HDF5 (CarPush2, 2026-12-25); on CarPush1's pool of the same day it gives that
file's figures. Prints one JSON line per `per_episode` row (recording settings: the row's `settings`, where
it has them, over the task's defaults).

    python benchmarks/bar_from_returns.py benchmarks/results/h100-20261225-carpush-scripted.jsonl
"""

from __future__ import annotations

import json
import sys

from train import scripted


def main(argv=None) -> int:
    path = (sys.argv[1:] if argv is None else argv)[0]
    with open(path) as f:
        rows = [json.loads(line) for line in f if line.strip()]
    for row in (r for r in rows if "per_episode" in r):
        ep = row["per_episode"]
        settings = {k: (tuple(v) if k == "grid" else v) for k, v in row.get("settings", {}).items()}
        st = scripted.stats_from_pool_returns(row["task"], ep["cost"], ep["reward"], **settings)
        print(json.dumps({"task": row["task"], "episodes": len(ep["cost"]),
                          "after_grid_filter": st["after_grid_filter"], "trajectories": st["trajectories"],
                          "criteria": st["criteria"], "pass": st["pass"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
