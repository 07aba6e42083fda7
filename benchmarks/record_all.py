"""Train behaviour agents and record the offline datasets of several tasks, one command.

    python benchmarks/record_all.py --tasks HopperVelocityV1,HalfCheetahVelocityV1 --out data/ \
        --runs runs/behaviour --seed 0            # train (GPU preset) + record + cards
    python benchmarks/record_all.py --tasks HopperVelocityV1 --out data/ --runs runs/behaviour --skip-train
                                                 # regenerate the datasets from the kept snapshots

Each task: `train.ppo_lagrangian.train_behaviour` writes snapshots to <runs>/<task>/seed<seed>/, then
`train.record.record` writes <out>/<EnvId>-<max_cost>-<n_traj>.hdf5 (+ .json manifest, .md card, .png).
Regeneration is deterministic given the snapshots and the seed. Prints a JSON summary of the quality bar.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from train.dataset_card import dataset_stats  # noqa: E402
from train.ppo_config import field_parser, task_config  # noqa: E402
from train.ppo_lagrangian import train_behaviour  # noqa: E402
from train.record import record  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", required=True, help="comma-separated task names")
    p.add_argument("--out", default="data", help="dataset directory (default data/)")
    p.add_argument("--runs", default="runs/behaviour", help="snapshot root (default runs/behaviour)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", choices=("cpu", "gpu"), default="gpu")
    p.add_argument("--skip-train", action="store_true", help="only record from existing snapshots")
    p.add_argument("--episodes-per-snapshot", type=int, default=20)
    p.add_argument("--noise-levels", default="0,0.2")
    p.add_argument("--max-per-bin", type=int, default=10)
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--ppo", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a PPOLagConfig field of the preset, e.g. --ppo num_updates=300 (repeatable)")
    a = p.parse_args(argv)
    overrides = {}
    for item in a.ppo:
        field, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError("no '='")
            overrides[field] = field_parser(field)(value)
        except (ValueError, TypeError) as e:
            p.error(f"--ppo expects FIELD=VALUE with a PPOLagConfig field, got {item!r}: {e}")
    summary = {}
    for task in [t for t in a.tasks.split(",") if t]:
        snaps = pathlib.Path(a.runs) / task / f"seed{a.seed}"
        if not a.skip_train:
            train_behaviour(task, snaps, task_config(task, a.preset, **overrides), seed=a.seed)
        path = record(task, snaps, a.out, seed=a.seed, episodes_per_snapshot=a.episodes_per_snapshot,
                      noise_levels=tuple(float(x) for x in a.noise_levels.split(",")),
                      max_per_bin=a.max_per_bin, overwrite=a.overwrite)
        s = dataset_stats(path)
        summary[task] = {"file": str(path), "pass": s["pass"],
                         **{k: v["pass"] for k, v in s["criteria"].items()}}
    print(json.dumps(summary, indent=1))
    return 0 if all(v["pass"] for v in summary.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
