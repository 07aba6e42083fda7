"""Demo bundles (train.bundle): the trajectory selection, cutting a recording, regeneration from snapshots, and
the datasets bundled in data/bundled (valid DSRL files whose manifests name where they came from)."""

import hashlib
import json
import pathlib

import numpy as np
import pytest

import envs
from _toy_env import toy_spec, write_toy_snapshots
from copdt_jax import dsrl_io
from train import bundle, scripted
from train.dataset_card import dataset_stats

ROOT = pathlib.Path(__file__).resolve().parents[1]
BUNDLED = ROOT / "data" / "bundled"
BEHAVIOUR = ROOT / "data" / "behaviour"
TASKS = ("SwimmerVelocityV0", "SwimmerVelocityV1", "PointCircle1", "PointCircle2")


def test_select_trajectories_keeps_the_frontier_and_half_safe():
    #            0    1    2    3    4    5    6    7    8    9   10   11
    costs = [0, 0, 0, 0, 5, 15, 30, 30, 60, 90, 120, 200]
    rewards = [1, 2, 3, 4, 9, 10, 11, 20, 12, 13, 14, 30]
    keep = bundle.select_trajectories(costs, rewards, np.arange(12), 6, frontier_bins=1, safe_frac=0.5)
    # frontier: best at <=10 (4), <=20 (5), <=40 (7), <=80 (7) and in the single cost bin (11) -> {4, 5, 7, 11};
    # 3 safe wanted, 1 in the frontier -> 2 more safe, spread over the safe rewards' ranking (0 and 3).
    assert keep.tolist() == [0, 3, 4, 5, 7, 11]
    assert bundle.select_trajectories(costs, rewards, [2, 9], 6).tolist() == [2, 9]  # fewer than n: all of them
    short = bundle.select_trajectories(costs, rewards, [0, 1, 2, 3, 4, 9], 5, frontier_bins=1, safe_frac=0.5)
    assert len(short) == 5 and {4, 9} <= set(short.tolist())


def _hand_recording(tmp_path, n=10, T=100):
    """A DSRL file of n trajectories of T steps; trajectory i: cost 1 in its first 10 i steps, reward return i + 1."""
    rng = np.random.default_rng(0)
    rows = n * T
    data = {"observations": rng.normal(size=(rows, 2)).astype(np.float32),
            "next_observations": rng.normal(size=(rows, 2)).astype(np.float32),
            "actions": rng.uniform(-1, 1, (rows, 2)).astype(np.float32),
            "rewards": np.repeat((np.arange(n) + 1.0) / T, T).astype(np.float32),
            "costs": (np.tile(np.arange(T), n) < np.repeat(10 * np.arange(n), T)).astype(np.float32),
            "terminals": np.zeros(rows, bool), "timeouts": np.tile(np.arange(T) == T - 1, n)}
    consts = dsrl_io.compute_constants(data, "ToyCost", "ToyCost", T)
    path = dsrl_io.write_dataset(tmp_path / dsrl_io.dsrl_filename("OfflineToyCost-v0", consts.max_cost, n), data,
                                 consts)
    return path, data


def test_bundle_cuts_a_recording_and_replaces_only_on_overwrite(tmp_path):
    src, full = _hand_recording(tmp_path)
    out = tmp_path / "bundled"
    path = bundle.bundle(src, out, 4, frontier_bins=1, safe_frac=0.25)
    data, consts = dsrl_io.read_dataset(path)
    assert path.name == "OfflineToyCost-v0-80-4.hdf5"  # max cost recomputed from the kept data
    manifest = json.loads(path.with_suffix(".json").read_text())
    keep = manifest["kept"]["source_trajectory"]
    # frontier {1 (best at cost <= 10), 2 (<= 20), 4 (<= 40), 8 (<= 80), 9 (the bin's best)} cut to 4, with one
    # safe trajectory (1) in it: round(0.25 x 4) safe wanted, none to add.
    assert keep == [1, 2, 4, 8] and manifest["trajectories_kept"] == 4
    rows = np.concatenate([np.arange(100 * i, 100 * i + 100) for i in keep])
    np.testing.assert_array_equal(data["costs"], full["costs"][rows])
    np.testing.assert_array_equal(data["observations"],
                                  full["observations"][rows].astype(np.float16).astype(np.float32))
    assert not np.array_equal(data["observations"], full["observations"][rows])
    assert (consts.rmax, consts.rmin) == pytest.approx((9.0, 2.0), rel=1e-3)
    assert manifest["source"]["sha256"] == hashlib.sha256(src.read_bytes()).hexdigest()
    assert manifest["source"]["manifest"] is None and manifest["generator"]["name"] == "recording"
    assert path.with_suffix(".md").exists() and path.with_suffix(".png").exists()

    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(FileExistsError, match="overwrite"):
        bundle.bundle(src, out, 3)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # nothing touched
    again = bundle.bundle(src, out, 3, overwrite=True)
    assert sorted(p.name for p in out.iterdir()) == sorted(again.with_suffix(s).name for s in bundle.CARD_SUFFIXES)
    with pytest.raises(ValueError, match="n_traj"):
        bundle.bundle(src, tmp_path / "other", 0)


def test_bundle_from_snapshots_is_deterministic_and_names_its_snapshots(tmp_path):
    spec = toy_spec(episode_length=8, name="ToyBundle")
    snaps = write_toy_snapshots(tmp_path / "snaps", spec)
    kw = dict(episodes_per_snapshot=6, noise_levels=(0.0, 0.5), task=spec, verbose=False)
    a = bundle.bundle_from_snapshots(snaps, tmp_path / "a", 10, **kw)
    b = bundle.bundle_from_snapshots(snaps, tmp_path / "b", 10, **kw)
    da, _ = dsrl_io.read_dataset(a)
    db, _ = dsrl_io.read_dataset(b)
    for k in dsrl_io.KEYS:
        np.testing.assert_array_equal(da[k], db[k])
    manifest = json.loads(a.with_suffix(".json").read_text())
    assert manifest["generator"]["name"] == "ppo_lagrangian" and manifest["trajectories_kept"] == 10
    assert manifest["source"]["recorded_with"]["noise_levels"] == [0.0, 0.5]
    snapshots = manifest["source"]["manifest"]["snapshots"]
    assert [s["file"] for s in snapshots] == sorted(p.name for p in snaps.glob("*.npz"))
    assert all(s["sha256"] == hashlib.sha256((snaps / s["file"]).read_bytes()).hexdigest() for s in snapshots)
    assert len(manifest["kept"]["snapshot_noise_episode"]) == 10
    with pytest.raises(FileNotFoundError, match="config.json"):
        bundle.bundle_from_snapshots(snaps, tmp_path / "c", 10, episodes_per_snapshot=2, verbose=False)


# ------------------------------------------------------------------------------------ the bundled datasets
def _bundled_files():
    return sorted(BUNDLED.glob("*.hdf5"))


def test_bundle_has_one_file_per_task_and_stays_small():
    files = _bundled_files()
    tasks = sorted(json.loads(f.with_suffix(".json").read_text())["task"] for f in files)
    assert tasks == sorted(TASKS)
    assert sum(f.stat().st_size for f in BUNDLED.iterdir()) < 16 * 2**20
    # Kept behaviour runs (data/behaviour: recorded tasks; data/behaviour-partial: runs kept for pooling):
    # small parameter files, not datasets -- under 4 MiB a task and 36 MiB in all. The snapshots hold only
    # the actor and the observation normaliser: about 90-115 kB each for a 128x128 navigation agent (2.7-4 MB
    # a 31-36-snapshot run), 20-30 kB for a 64x64 velocity agent. The tree and the GPU wheels travel to the
    # device tool together, at most 64 MiB a call (docs/datasets.md, "Kept runs and the device tool's limit").
    sizes = {}
    for root in (BEHAVIOUR, BEHAVIOUR.with_name("behaviour-partial")):
        for f in root.rglob("*"):
            if f.is_file():
                task = f.relative_to(root).parts[0]
                sizes[task] = sizes.get(task, 0) + f.stat().st_size
    assert sizes and max(sizes.values()) < 4 * 2**20, sizes
    assert sum(sizes.values()) < 36 * 2**20, sizes


@pytest.mark.parametrize("path", _bundled_files(), ids=lambda p: p.name)
def test_bundled_files_are_valid_dsrl_datasets(path):
    manifest = json.loads(path.with_suffix(".json").read_text())
    spec = envs.spec(manifest["task"])
    data, consts = dsrl_io.read_dataset(path, obs_dim=spec.observation_size, act_dim=spec.action_size)
    assert (consts.task, consts.env_group, consts.episode_length) == (spec.name, spec.env_group, spec.episode_length)
    starts, ends = dsrl_io.trajectory_bounds(data)
    assert dsrl_io.parse_dsrl_filename(path) == (scripted.dsrl_env_id(spec), consts.max_cost, len(starts))
    assert 100 <= len(starts) <= 200 and len(manifest["kept"][next(iter(manifest["kept"]))]) == len(starts)
    assert np.all(ends - starts == spec.episode_length)
    assert np.all(np.abs(data["actions"]) <= 1.0)
    assert np.array_equal(data["observations"][1:][~data["timeouts"][:-1]],
                          data["next_observations"][:-1][~data["timeouts"][:-1]])
    assert np.array_equal(data["observations"], data["observations"].astype(np.float16).astype(np.float32))
    for suffix in (".md", ".png"):
        assert path.with_suffix(suffix).exists()
    if manifest["generator"]["name"] == "ppo_lagrangian":
        # Cut from a recording of the behaviour run kept in data/behaviour/<task>: every snapshot it names is
        # there, byte for byte, so `copdt bundle --from-snapshots` can regenerate it; and it passes the bar.
        assert len(starts) == manifest["selection"]["n_traj"]
        recorded_with = manifest["source"]["recorded_with"]
        assert recorded_with["snapshots"] == f"data/behaviour/{spec.name}"
        snapshots = manifest["source"]["manifest"]["snapshots"]
        assert len(snapshots) >= 10
        for s in snapshots:
            assert hashlib.sha256((ROOT / s["dir"] / s["file"]).read_bytes()).hexdigest() == s["sha256"], s
        assert bundle.snapshot_task(ROOT / recorded_with["snapshots"]) == spec.name
        assert dataset_stats(path)["pass"]
    else:
        assert manifest["generator"]["name"] == scripted.SWEEPS[spec.name]["generator"] and manifest["seed"] == 0
        assert len(starts) == scripted.recording_settings(spec.name)["n_traj"]


def _kept_runs():
    """(task, run directory) of every kept behaviour run: data/behaviour/<task>/ (or the runs its recipe pools,
    data/behaviour/PointPush1/<run>/) and data/behaviour-partial/<task>/<run>/."""
    from train.regenerate import load_recipe, run_dirs
    runs = [(d.name, r) for d in sorted(BEHAVIOUR.iterdir()) if d.is_dir() for r in run_dirs(d, load_recipe(d))]
    partial = BEHAVIOUR.with_name("behaviour-partial")
    runs += [(t.name, r) for t in sorted(partial.iterdir()) if t.is_dir() for r in sorted(t.iterdir()) if r.is_dir()]
    return runs


@pytest.mark.parametrize("task,run", _kept_runs(), ids=lambda x: x if isinstance(x, str) else x.name)
def test_kept_runs_are_snapshots_of_their_task(task, run):
    # What `copdt record --snapshots RUN` and `--ppo init_from=...` rely on: the run's config names the task of
    # its directory (a speed-commanded run, whose cost is not trained on, may be kept under another version of
    # its task: HopperVelocityV0 holds a run trained on V1), and every snapshot loads with an actor sized for
    # that task's observations (one more input with a Sauté budget or a target speed) and actions.
    from train.ppo_config import augmented_feature
    from train.record import may_record_on
    from train.snapshots import list_snapshots, load_snapshot
    config = json.loads((run / "config.json").read_text())
    spec = envs.spec(task)
    assert may_record_on(config, spec), run
    snaps = list_snapshots(run)
    assert snaps, run
    for path in snaps:
        arrays, meta = load_snapshot(path)
        extra = augmented_feature(meta["config"]) is not None
        assert (meta["task"], meta["action_size"]) == (config["task"], spec.action_size), path
        assert meta["observation_size"] == spec.observation_size + int(extra), path
        kernel = arrays["actor"]["mean"]["params"]["Dense_0"]["kernel"]
        assert kernel.shape[0] == meta["observation_size"], path
        assert arrays["actor"]["log_std"].shape == (spec.action_size,), path
