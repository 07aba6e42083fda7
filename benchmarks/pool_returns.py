"""One JSON line per scripted recording: its figures and the pool's per-episode returns (a results row).

`python -m train.scripted ... --pool-cache P --out D` keeps the rolled-out pool as `P/<task>-<seed>-<N>.npz`
and writes `D/<stem>.hdf5` with its manifest `D/<stem>.json`. Files of full size (40-160 MB) do not come back
from the card; this row does: the per-episode caution level u, reward and cost returns (what
`benchmarks/bar_from_returns.py` re-derives the quality bar from, with the recording's `settings`), the
file's SHA-256 and the bar that `copdt stats` prints for it.

    python benchmarks/pool_returns.py POOL.npz DATA_DIR [key=value ...]   # extra keys: card, date, command...
"""

from __future__ import annotations

import hashlib
import json
import pathlib
import sys

import numpy as np


def pool_row(pool: pathlib.Path, data_dir: pathlib.Path) -> dict:
    """Per-episode returns of `pool` and the figures of the file recorded from it in `data_dir`."""
    from train.dataset_card import dataset_stats  # noqa: PLC0415
    from train.scripted import pool_returns  # noqa: PLC0415

    task, seed, n = pool.stem.rsplit("-", 2)
    reward, cost, params = pool_returns(pool)
    u = params.get("u")
    manifests = [m for m in (json.loads(p.read_text()) for p in sorted(data_dir.glob("*.json")))
                 if m.get("task") == task and m.get("episodes_rolled_out") == int(n) and m.get("seed") == int(seed)]
    if len(manifests) != 1:
        raise ValueError(f"{data_dir}: expected one manifest of {task} (seed {seed}, {n} episodes), "
                         f"found {len(manifests)}")
    m = manifests[0]
    path = data_dir / m["file"]
    stats = dataset_stats(path)
    row = {"task": task, "seed": int(seed), "episodes": int(n), "rollout_s": m.get("rollout_seconds"),
           "file": m["file"], "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
           "after_grid_filter": m["after_grid_filter"], "trajectories": m["trajectories_kept"],
           "settings": {"n_traj": m["trajectories_kept"], "max_per_bin": m["max_per_bin"], "grid": m["grid"]},
           "criteria": stats["criteria"], "pass": stats["pass"],
           "per_episode": {"reward": reward.round(4).tolist(), "cost": cost.round(4).tolist()}}
    if u is not None:
        row["per_episode"]["u"] = np.asarray(u).round(5).tolist()
    return row


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) < 2:
        raise SystemExit(__doc__)
    extra = dict(a.split("=", 1) for a in args[2:])
    print(json.dumps({**extra, **pool_row(pathlib.Path(args[0]), pathlib.Path(args[1]))}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
