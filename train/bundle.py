"""Small demo datasets cut from full recordings, for bundling inside the repository.

    python -m train.bundle data/OfflineHopperVelocityGymnasium-v1-*.hdf5 --out data/bundled --n-traj 150

Keeps `n_traj` whole trajectories spread evenly over the cost-return ranking of the source file (so the
cost range and the safe/unsafe mix are kept), and rounds float values to float16 precision (still stored as
float32, DSRL's dtype) so that gzip+shuffle compress them about 3x. Constants (Rmax, Rmin, max cost) are
recomputed from the kept data; the source file and its manifest are named in the output's attributes.
A bundle is demo data for the README's main job, not a benchmark dataset.
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np

from copdt_jax import dsrl_io


def subsample(data: dict, n_traj: int, round_fp16: bool = True) -> dict:
    """`n_traj` trajectories evenly spaced in cost-return rank (all of them if there are fewer)."""
    starts, ends = dsrl_io.trajectory_bounds(data)
    _, cost_returns = dsrl_io.episode_returns(data)
    order = np.argsort(cost_returns, kind="stable")
    keep = np.sort(order[np.unique(np.linspace(0, len(order) - 1, min(n_traj, len(order))).round().astype(int))])
    rows = np.concatenate([np.arange(starts[i], ends[i]) for i in keep])
    out = {k: np.asarray(v)[rows] for k, v in data.items()}
    if round_fp16:
        for k in ("observations", "next_observations", "actions", "rewards"):
            out[k] = out[k].astype(np.float16).astype(np.float32)
    return out


def bundle(src: str | pathlib.Path, out_dir: str | pathlib.Path, n_traj: int = 150, overwrite: bool = False) -> pathlib.Path:
    data, const = dsrl_io.read_dataset(src)
    small = subsample(data, n_traj)
    new_const = dsrl_io.compute_constants(small, const.task, const.env_group, const.episode_length)
    parsed = dsrl_io.parse_dsrl_filename(pathlib.Path(src).name)
    env_id = parsed[0] if parsed else const.task
    path = pathlib.Path(out_dir) / dsrl_io.dsrl_filename(env_id, new_const.max_cost, len(dsrl_io.trajectory_bounds(small)[0]))
    return dsrl_io.write_dataset(path, small, new_const, overwrite=overwrite)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.bundle", description=__doc__.split("\n")[0])
    p.add_argument("files", nargs="+", help="full DSRL-format recordings")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--n-traj", type=int, default=150, help="trajectories to keep per task (default 150)")
    p.add_argument("--overwrite", action="store_true")
    a = p.parse_args(argv)
    for f in a.files:
        print(bundle(f, a.out, a.n_traj, a.overwrite))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
