"""Small demo datasets cut from full recordings, for bundling inside the repository.

    python -m train.bundle data/OfflinePointCircle1Gymnasium-v0-465-805.hdf5 --out data/bundled --n-traj 150
    python -m train.bundle --from-snapshots data/behaviour/PointCircle1 --out data/bundled --n-traj 150
                                            # regenerate: record the kept snapshots, then cut (deterministic)

A bundle keeps `n_traj` whole trajectories of the source chosen by `select_trajectories`: the reward-cost
frontier (the best reward at each budget and in each cost interval), about half of them safe at the smallest
budget spread over their reward ranking, and the rest spread over the cost-return ranking of the unsafe ones, so
the cost range, the frontier and enough safe behaviour for budget 10 survive the cut. Float values are rounded to
float16 precision (still stored as float32, DSRL's dtype) so that gzip+shuffle compress them about 3x.
Constants (Rmax, Rmin, max cost) are recomputed from the kept data. Next to `<EnvId>-<max_cost>-<n>.hdf5` it
writes the `.json` manifest (the source file and its sha256, the source recording's manifest -- snapshots with
their sha256, seed, noise levels -- and which source trajectories were kept) and the dataset card (`.md`, `.png`).
A bundle is demo data for the README's main job, not a benchmark dataset.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import tempfile
from typing import Sequence

import numpy as np

from copdt_jax import dsrl_io
from eval.report import atomic_write
from train.dataset_card import dataset_card
from train.record import file_sha256, parse_floats, record, use_deterministic_gpu_kernels

FLOAT16_KEYS = ("observations", "next_observations", "actions", "rewards")
CARD_SUFFIXES = (".hdf5", ".json", ".md", ".png")


def round_to_float16(data: dict) -> dict:
    """Observations, actions and rewards rounded to float16 precision (kept as float32)."""
    return {k: (np.asarray(v).astype(np.float16).astype(np.float32) if k in FLOAT16_KEYS else v)
            for k, v in data.items()}


def take_trajectories(data: dict, keep: np.ndarray) -> dict:
    """The rows of the trajectories `keep` (indices in `dsrl_io.trajectory_bounds` order), in that order."""
    starts, ends = dsrl_io.trajectory_bounds(data)
    rows = np.concatenate([np.arange(starts[i], ends[i]) for i in keep])
    return {k: np.asarray(v)[rows] for k, v in data.items()}


def _spread(order: np.ndarray, m: int) -> np.ndarray:
    """m entries of `order` evenly spaced along it (all of them when m >= len(order))."""
    if m >= len(order):
        return order
    if m <= 0:
        return order[:0]
    return order[np.unique(np.linspace(0, len(order) - 1, m).round().astype(np.int64))]


def select_trajectories(costs, rewards, candidates, n: int, *, frontier_bins: int = 12,
                        budgets: tuple[float, ...] = (10, 20, 40, 80), safe_budget: float = 10,
                        safe_frac: float = 0.5) -> np.ndarray:
    """`n` of the `candidates` (pool indices), sorted.

    1. The reward-cost frontier: the best reward return among the candidates with cost return <= b for each
       budget b, and the best in each of `frontier_bins` equal intervals of the candidates' cost returns.
    2. Up to round(safe_frac * n) trajectories with cost return <= safe_budget in all (frontier included), the
       others of them evenly spread over their reward-return ranking -- demo data needs enough safe behaviour
       for the smallest budget.
    3. The rest: the unsafe candidates evenly spread over their cost-return ranking, topped up from the safe
       ones if too few.
    """
    candidates = np.asarray(candidates)
    if len(candidates) <= n:
        return np.sort(candidates)
    c, r = np.asarray(costs, np.float64)[candidates], np.asarray(rewards, np.float64)[candidates]
    front = [np.flatnonzero(c <= b)[np.argmax(r[c <= b])] for b in budgets if np.any(c <= b)]
    edges = np.linspace(c.min(), c.max(), frontier_bins + 1)
    col = np.clip(np.searchsorted(edges, c, side="right") - 1, 0, frontier_bins - 1)
    front += [np.flatnonzero(col == b)[np.argmax(r[col == b])] for b in np.unique(col)]
    front = np.unique(np.array(front, np.int64))[:n]
    safe = c <= safe_budget
    others = np.setdiff1d(np.arange(len(candidates)), front)
    safe_left = others[safe[others]]
    unsafe_left = others[~safe[others]]
    n_safe = max(0, min(round(safe_frac * n) - int(safe[front].sum()), len(safe_left)))
    pick_safe = _spread(safe_left[np.argsort(r[safe_left], kind="stable")], n_safe)
    n_rest = n - len(front) - len(pick_safe)
    pick_unsafe = _spread(unsafe_left[np.argsort(c[unsafe_left], kind="stable")], n_rest)
    short = n_rest - len(pick_unsafe)
    if short > 0:
        spare = np.setdiff1d(safe_left, pick_safe)
        pick_safe = np.concatenate([pick_safe, _spread(spare[np.argsort(r[spare], kind="stable")], short)])
    return np.sort(candidates[np.concatenate([front, pick_safe, pick_unsafe])])


def remove_stale_files(out_dir: pathlib.Path, env_id: str, keep: pathlib.Path) -> None:
    """Deletes the other `<env_id>-<max_cost>-<n>` datasets (and their manifest/card) of `out_dir`; called once
    the new file `keep` is in place, so a failure never leaves the directory without the task."""
    for old in out_dir.glob(f"{env_id}-*"):
        if (old.suffix in CARD_SUFFIXES and old.with_suffix("") != keep.with_suffix("")
                and dsrl_io.parse_dsrl_filename(old.with_suffix(".hdf5").name)):
            old.unlink()


def bundle(src: str | pathlib.Path, out_dir: str | pathlib.Path, n_traj: int = 150, *, overwrite: bool = False,
           frontier_bins: int = 12, safe_budget: float = 10, safe_frac: float = 0.5, card: bool = True,
           recorded_with: dict | None = None) -> pathlib.Path:
    """Cuts `n_traj` trajectories of the recording `src` into `out_dir` (module doc); returns the HDF5 path.

    An existing bundle of the same task in `out_dir` is an error unless overwrite=True, which replaces it (the
    old files are removed only after the new ones are written). `recorded_with`: how `src` was made (stored in
    the manifest; `bundle_from_snapshots` passes the recording command).
    """
    src, out_dir = pathlib.Path(src), pathlib.Path(out_dir)
    if not isinstance(n_traj, (int, np.integer)) or n_traj < 1:
        raise ValueError(f"n_traj must be a positive integer, got {n_traj!r}")
    data, const = dsrl_io.read_dataset(src)
    parsed = dsrl_io.parse_dsrl_filename(src.name)
    env_id = parsed[0] if parsed else const.task
    existing = [p for p in out_dir.glob(f"{env_id}-*.hdf5") if dsrl_io.parse_dsrl_filename(p.name)]
    if existing and not overwrite:
        raise FileExistsError(f"{out_dir} already holds {existing[0].name} for {const.task}; pass --overwrite "
                              "to replace it")
    rets, crets = dsrl_io.episode_returns(data)
    keep = select_trajectories(crets, rets, np.arange(len(rets)), n_traj, frontier_bins=frontier_bins,
                               safe_budget=safe_budget, safe_frac=safe_frac)
    small = round_to_float16(take_trajectories(data, keep))
    new_const = dsrl_io.compute_constants(small, const.task, const.env_group, const.episode_length)
    path = out_dir / dsrl_io.dsrl_filename(env_id, new_const.max_cost, len(keep))
    dsrl_io.write_dataset(path, small, new_const, overwrite=overwrite, compression=9)  # gzip level 9
    src_manifest_path = src.with_suffix(".json")
    src_manifest = json.loads(src_manifest_path.read_text()) if src_manifest_path.exists() else None
    source_kept = src_manifest.pop("kept", None) if src_manifest else None
    manifest = {
        "task": const.task, "env_id": env_id, "file": path.name,
        "generator": {"name": "ppo_lagrangian" if src_manifest and "snapshots" in src_manifest else "recording"},
        "source": {"file": src.name, "sha256": file_sha256(src), "trajectories": int(len(rets)),
                   "recorded_with": recorded_with, "manifest": src_manifest},
        "selection": {"n_traj": int(n_traj), "frontier_bins": int(frontier_bins), "safe_budget": safe_budget,
                      "safe_frac": safe_frac},
        "trajectories_kept": int(len(keep)), "transitions": int(len(small["rewards"])), "float16_rounded": True,
        "constants": new_const.to_attrs(),
        "kept": {"source_trajectory": keep.tolist(),
                 **({"snapshot_noise_episode": [source_kept[i] for i in keep]} if source_kept else {})},
    }
    atomic_write(str(path.with_suffix(".json")), json.dumps(manifest, indent=1) + "\n")
    if card:
        dataset_card(path)
    remove_stale_files(out_dir, env_id, path)
    return path


def snapshot_task(snapshot_dir: str | pathlib.Path) -> str:
    """The task of a behaviour run directory (its config.json, written by train.ppo_lagrangian)."""
    cfg = pathlib.Path(snapshot_dir) / "config.json"
    try:
        task = json.loads(cfg.read_text())["task"]
    except FileNotFoundError:
        raise FileNotFoundError(f"{cfg}: no config.json; expected a behaviour run directory "
                                "(train.ppo_lagrangian --out-dir)") from None
    except (json.JSONDecodeError, KeyError, TypeError):
        raise ValueError(f"{cfg}: expected a JSON object with a 'task' key") from None
    return str(task)


def bundle_from_snapshots(snapshot_dir: str | pathlib.Path, out_dir: str | pathlib.Path, n_traj: int = 150, *,
                          seed: int = 0, episodes_per_snapshot: int = 20,
                          noise_levels: Sequence[float] = (0.0, 0.2), overwrite: bool = False,
                          task=None, verbose: bool = True) -> pathlib.Path:
    """Records the snapshots of one behaviour run (train.record.record with its default grid filter, into a
    temporary directory) and bundles the recording; deterministic given the snapshots and `seed`. `task`
    (a name or TaskSpec) defaults to the run's config.json. Returns the bundle's HDF5 path."""
    task = snapshot_task(snapshot_dir) if task is None else task
    recorded_with = {"snapshots": str(snapshot_dir), "seed": int(seed),
                     "episodes_per_snapshot": int(episodes_per_snapshot),
                     "noise_levels": [float(x) for x in noise_levels]}
    with tempfile.TemporaryDirectory(prefix="copdt-bundle-") as tmp:
        full = record(task, snapshot_dir, tmp, seed=seed, episodes_per_snapshot=episodes_per_snapshot,
                      noise_levels=noise_levels, card=False, verbose=verbose)
        return bundle(full, out_dir, n_traj, overwrite=overwrite, recorded_with=recorded_with)


def main(argv=None) -> int:
    use_deterministic_gpu_kernels()  # before JAX starts its backend
    p = argparse.ArgumentParser(prog="python -m train.bundle", description=__doc__.split("\n")[0])
    p.add_argument("files", nargs="*", help="full DSRL-format recordings")
    p.add_argument("--from-snapshots", nargs="+", default=[], metavar="DIR",
                   help="behaviour run directories (config.json + snapshots) to record and then bundle")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--n-traj", type=int, default=150, help="trajectories to keep per task (default 150)")
    p.add_argument("--seed", type=int, default=0, help="--from-snapshots: seed of the recording (default 0)")
    p.add_argument("--episodes-per-snapshot", type=int, default=20,
                   help="--from-snapshots: episodes per snapshot and noise level (default 20)")
    p.add_argument("--noise-levels", type=parse_floats, default=(0.0, 0.2),
                   help="--from-snapshots: comma-separated action-noise sigmas (default 0,0.2)")
    p.add_argument("--overwrite", action="store_true", help="replace the task's existing bundle in --out")
    a = p.parse_args(argv)
    if not a.files and not a.from_snapshots:
        p.error("give recordings (FILES) or --from-snapshots DIR")
    if a.n_traj < 1:
        p.error(f"--n-traj must be >= 1, got {a.n_traj}")
    for f in a.files:
        print(bundle(f, a.out, a.n_traj, overwrite=a.overwrite))
    for d in a.from_snapshots:
        print(bundle_from_snapshots(d, a.out, a.n_traj, seed=a.seed, episodes_per_snapshot=a.episodes_per_snapshot,
                                    noise_levels=a.noise_levels, overwrite=a.overwrite))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
