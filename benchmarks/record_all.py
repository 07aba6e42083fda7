"""Train behaviour agents and record the offline datasets of several tasks, one command.

    python benchmarks/record_all.py --tasks HopperVelocityV1,HalfCheetahVelocityV1 --out data/ \
        --runs runs/behaviour --seeds 0 1         # train (GPU preset, one agent per seed) + record + cards
    python benchmarks/record_all.py --tasks HopperVelocityV1 --out data/ --runs runs/behaviour --skip-train
                                                 # regenerate the datasets from the kept snapshots
    python benchmarks/record_all.py --tasks HopperVelocityV1 --skip-record --time-limit 400   # train 400 s,
    python benchmarks/record_all.py --tasks HopperVelocityV1 --skip-record --resume           # then go on

Each task: `train.ppo_lagrangian.train_behaviour` writes snapshots to <runs>/<task>/seed<seed>/ for every
seed of --seeds, then `train.record.record` pools the snapshots of all those runs (as DSRL pooled its runs)
and writes <out>/<EnvId>-<max_cost>-<n_traj>.hdf5 (+ .json manifest, .md card, .png), seeded with the first
seed. Regeneration is deterministic given the snapshots and the seeds. Prints a JSON summary of the quality bar.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from copdt_jax import compiled_code  # noqa: E402
from copdt_jax.checkpoint import CheckpointError  # noqa: E402
from train.dataset_card import dataset_stats  # noqa: E402
from train.ppo_config import (add_env_option_argument, add_resume_arguments, field_parser, task_config,  # noqa: E402
                              task_spec_or_exit)
from train.ppo_lagrangian import train_behaviour  # noqa: E402
from train.record import parse_floats, record  # noqa: E402
from train.snapshots import list_snapshots  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", required=True, help="comma-separated task names")
    p.add_argument("--out", default="data", help="dataset directory (default data/)")
    p.add_argument("--runs", default="runs/behaviour", help="snapshot root (default runs/behaviour)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0],
                   help="one behaviour agent per seed, pooled; the first seeds the recording (default 0)")
    p.add_argument("--preset", choices=("cpu", "gpu"), default="gpu")
    p.add_argument("--skip-train", action="store_true", help="only record from existing snapshots")
    p.add_argument("--skip-record", action="store_true", help="only train (record later with --skip-train)")
    p.add_argument("--episodes-per-snapshot", type=int, default=20)
    p.add_argument("--noise-levels", type=parse_floats, default=(0.0, 0.2),
                   help="comma-separated action-noise sigmas (default 0,0.2)")
    p.add_argument("--max-per-bin", type=int, default=10)
    p.add_argument("--max-episodes-per-call", type=int, default=None,
                   help="episodes per device call of the recording (default 4096 on an accelerator, 128 on the "
                        "CPU; the data do not depend on it)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-plot", action="store_true", help="dataset cards without the scatter plot (no matplotlib)")
    p.add_argument("--ppo", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a PPOLagConfig field of the preset, e.g. --ppo num_updates=300 (repeatable)")
    add_env_option_argument(p)
    add_resume_arguments(p)
    a = p.parse_args(argv)
    if a.skip_train and a.skip_record:
        p.error("--skip-train and --skip-record together leave nothing to do")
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
    for name in [t for t in a.tasks.split(",") if t]:
        compiled_code.release_if_near_limit()  # each task compiles its own training and roll-outs
        task = task_spec_or_exit(p, name, a.env_options)
        runs = [pathlib.Path(a.runs) / task.name / f"seed{seed}" for seed in a.seeds]
        if not a.skip_train:
            for seed, snaps in zip(a.seeds, runs):
                try:
                    train_behaviour(task, snaps, task_config(task, a.preset, **overrides), seed=seed,
                                    resume=a.resume, until_update=a.until_update, time_limit_s=a.time_limit)
                except (FileExistsError, CheckpointError) as e:
                    p.error(str(e))
        else:  # regeneration after a cut-off training: the runs that got as far as a snapshot
            missing = [r for r in runs if not list_snapshots(r)]
            if missing and len(missing) < len(runs):
                print(f"[{task.name}] no snapshots in {', '.join(map(str, missing))}: recording from the other runs",
                      file=sys.stderr)
                runs = [r for r in runs if r not in missing]
        if a.skip_record:
            continue
        path = record(task, runs, a.out, seed=a.seeds[0], episodes_per_snapshot=a.episodes_per_snapshot,
                      noise_levels=a.noise_levels, max_per_bin=a.max_per_bin, overwrite=a.overwrite,
                      max_episodes_per_call=a.max_episodes_per_call, plot=not a.no_plot)
        s = dataset_stats(path)
        summary[task.name] = {"file": str(path), "pass": s["pass"],
                         **{k: v["pass"] for k, v in s["criteria"].items()}}
    print(json.dumps(summary, indent=1))
    return 0 if all(v["pass"] for v in summary.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
