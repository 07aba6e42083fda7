"""Recording: DSRL file validity, trajectory splitting at terminals/timeouts, the grid filter, determinism,
and the dataset stats / card on a hand-built dataset."""

import json

import jax
import numpy as np
import pytest

from _scripts import load_benchmark
from _toy_env import ToyCostEnv, toy_spec, write_toy_snapshots
from copdt_jax import dsrl_io
from train import networks as nets
from train.dataset_card import (dataset_card, dataset_stats, reward_cost_frontier, stats_from_returns,
                                upper_reward_curve)
from train.record import _STEP_KEYS, grid_filter, main, make_recording_episode_fn, record, rollout_snapshots
from train.snapshots import save_snapshot

T = 12
SPEC = toy_spec(episode_length=T, terminate_above=0.8, name="ToyCostTerm")  # ~10% termination per step


@pytest.fixture(scope="module")
def snapshot_dir(tmp_path_factory):
    return write_toy_snapshots(tmp_path_factory.mktemp("snaps"), SPEC)


KW = dict(episodes_per_snapshot=16, noise_levels=(0.0, 0.5), grid=(4, 4), max_per_bin=6, card=False,
          verbose=False)


@pytest.fixture(scope="module")
def recorded(snapshot_dir, tmp_path_factory):
    return record(SPEC, snapshot_dir, tmp_path_factory.mktemp("data"), seed=0, **KW)


def test_record_manifest_names_the_software(recorded):
    software = json.loads(recorded.with_suffix(".json").read_text())["software"]
    assert (software["jax"], software["backend"]) == (jax.__version__, jax.default_backend())
    assert software["device"] == jax.devices()[0].device_kind and software["mujoco"]


def test_record_writes_a_valid_dsrl_file(recorded):
    name = dsrl_io.parse_dsrl_filename(recorded)
    data, consts = dsrl_io.read_dataset(recorded, obs_dim=2, act_dim=2)
    rets, crets = dsrl_io.episode_returns(data)
    assert name == ("OfflineToyCostTermGymnasium-v0", consts.max_cost, len(rets))
    assert consts.task == "ToyCostTerm" and consts.episode_length == T
    assert consts.rmax == pytest.approx(rets.max(), rel=1e-5) and consts.rmin == pytest.approx(rets.min(), rel=1e-5)
    assert consts.max_cost == crets.max()
    assert all(data[k].dtype == np.float32 for k in dsrl_io.FLOAT_KEYS)
    assert np.all(np.abs(data["actions"]) <= 1.0)
    manifest = json.loads(recorded.with_suffix(".json").read_text())
    assert manifest["episodes_rolled_out"] == 3 * 2 * 16 and manifest["trajectories_kept"] == len(rets)
    assert len(manifest["snapshots"]) == 3 and len(manifest["kept"]) == len(rets)
    kept = np.array(manifest["kept_returns"])  # [reward return, cost return, length], in file order
    starts, ends = dsrl_io.trajectory_bounds(data)
    np.testing.assert_allclose(kept[:, 0], rets, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(kept[:, 1], crets)
    np.testing.assert_array_equal(kept[:, 2], ends - starts)


def test_trajectories_split_at_terminals_and_timeouts(recorded):
    data, _ = dsrl_io.read_dataset(recorded)
    trajs = dsrl_io.split_trajectories(data)
    n_term = 0
    for tr in trajs:
        n = len(tr["rewards"])
        np.testing.assert_allclose(tr["observations"][:, 1] * 10, np.arange(n), atol=1e-5)  # starts at reset
        np.testing.assert_array_equal(tr["next_observations"][:-1], tr["observations"][1:])
        assert not tr["terminals"][:-1].any() and not tr["timeouts"][:-1].any()
        if tr["terminals"][-1]:
            n_term += 1
            assert not tr["timeouts"][-1] and tr["next_observations"][-1, 0] > 0.8 and n <= T
        else:
            assert tr["timeouts"][-1] and n == T
            assert np.all(tr["next_observations"][:, 0] <= 0.8)
    assert 0 < n_term < len(trajs)


def test_record_is_deterministic(recorded, snapshot_dir, tmp_path):
    again = record(SPEC, snapshot_dir, tmp_path / "a", seed=0, max_episodes_per_call=40, **KW)  # other batching
    assert again.name == recorded.name
    d0, _ = dsrl_io.read_dataset(recorded)
    d1, _ = dsrl_io.read_dataset(again)
    for k in dsrl_io.KEYS:
        np.testing.assert_array_equal(d0[k], d1[k])
    other = record(SPEC, snapshot_dir, tmp_path / "b", seed=1, **KW)
    d2, _ = dsrl_io.read_dataset(other)
    assert d2["observations"].shape != d0["observations"].shape or not np.array_equal(d2["observations"],
                                                                                   d0["observations"])


def test_snapshots_of_several_runs_are_pooled(snapshot_dir, tmp_path):
    other = tmp_path / "other_run"
    for u, width in ((0, 8), (10, 4)):  # the second snapshot has another network: it gets its own roll-out
        params = nets.make_networks(2, 2, (width,), "tanh").init(jax.random.PRNGKey(7 + u))
        norm = nets.normaliser_init(2)
        save_snapshot(other, jax.device_get({"actor": params["actor"], "obs_norm": {
            "mean": norm.mean, "var": norm.var, "count": norm.count}}), {
            "task": SPEC.name, "update": u, "observation_size": 2, "action_size": 2, "hidden_sizes": [width],
            "activation": "tanh", "obs_clip": 10.0, "episode_length": T})
    kw = dict(episodes_per_snapshot=3, noise_levels=(0.0, 0.5), verbose=False)
    mixed, mixed_info, mixed_paths, _ = rollout_snapshots(SPEC, [snapshot_dir, other], **kw)
    assert len(mixed) == 5 * 2 * 3 and [i[0] for i in mixed_info] == [s for s in range(5) for _ in range(6)]
    (other / "snapshot_0000010.npz").unlink()
    (other / "snapshot_0000010.json").unlink()
    one, info1, paths1, _ = rollout_snapshots(SPEC, snapshot_dir, **kw)
    pooled, info2, paths2, _ = rollout_snapshots(SPEC, [snapshot_dir, other], max_episodes_per_call=6, **kw)
    assert len(paths1) == 3 and paths2 == paths1 + [other / "snapshot_0000000.npz"]
    assert len(one) == 3 * 2 * 3 and len(pooled) == 4 * 2 * 3 and info2[:len(info1)] == info1
    for a, b in zip(one, pooled):  # the first run's episodes do not depend on what is pooled after it
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    for a, b in zip(pooled, mixed):  # nor on a snapshot of another network size pooled after them all
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(pooled[-1]["actions"], pooled[len(one) - 1]["actions"])
    with pytest.raises(ValueError, match="twice"):
        rollout_snapshots(SPEC, [snapshot_dir, snapshot_dir], verbose=False)
    with pytest.raises(FileNotFoundError, match="nowhere"):
        rollout_snapshots(SPEC, [snapshot_dir, tmp_path / "nowhere"], verbose=False)
    with pytest.raises(ValueError, match="max_episodes_per_call"):
        rollout_snapshots(SPEC, snapshot_dir, max_episodes_per_call=0, verbose=False)


def test_grid_filter_thins_bins_and_is_deterministic():
    rng = np.random.default_rng(0)
    c, r = rng.uniform(0, 100, 2000), rng.uniform(-5, 5, 2000)
    c[:300] = 3.0  # one dense cell
    kept = grid_filter(c, r, bins=(10, 5), max_per_bin=7, seed=3)
    assert np.all(np.diff(kept) > 0)
    np.testing.assert_array_equal(kept, grid_filter(c, r, bins=(10, 5), max_per_bin=7, seed=3))
    assert not np.array_equal(kept, grid_filter(c, r, bins=(10, 5), max_per_bin=7, seed=4))
    cx = np.clip(np.floor((c[kept] - c.min()) / ((c.max() - c.min()) / 10)), 0, 9)
    ry = np.clip(np.floor((r[kept] - r.min()) / ((r.max() - r.min()) / 5)), 0, 4)
    _, counts = np.unique(cx * 5 + ry, return_counts=True)
    assert counts.max() <= 7 and len(kept) == 7 * 50  # 2000 points fill every one of the 50 cells
    # hand example: cells over [0, 4] x [0, 1] in 2 x 1 bins; cost 9 is above cost_range and dropped
    c2, r2 = np.array([0.0, 0.5, 1.0, 3.0, 4.0, 9.0]), np.array([0.0, 0.2, 1.0, 0.5, 0.1, 0.3])
    k2 = grid_filter(c2, r2, bins=(2, 1), max_per_bin=2, cost_range=(None, 4.0), seed=0)
    assert len(k2) == 4 and 5 not in k2 and {3, 4} <= set(k2.tolist())


def _hand_dataset():
    """62 trajectories of 120 steps with chosen (cost return, reward return)."""
    spec = [(5, 10.0)] * 55 + [(50, 20.0)] * 5 + [(110, 30.0), (0, 0.0)]
    L = 120
    keys = {k: [] for k in dsrl_io.KEYS}
    for i, (c, R) in enumerate(spec):
        costs = np.zeros(L, np.float32)
        costs[:c] = 1
        keys["costs"].append(costs)
        keys["rewards"].append(np.full(L, R / L, np.float32))
        keys["observations"].append(np.full((L, 3), i, np.float32))
        keys["next_observations"].append(np.full((L, 3), i, np.float32))
        keys["actions"].append(np.zeros((L, 1), np.float32))
        keys["terminals"].append(np.zeros(L, bool))
        keys["timeouts"].append(np.eye(1, L, L - 1, dtype=bool)[0])
    return {k: np.concatenate(v) for k, v in keys.items()}


def test_stats_and_card_on_a_hand_built_dataset(tmp_path):
    data = _hand_dataset()
    consts = dsrl_io.compute_constants(data, "HandTask", "Hand", 120)
    path = dsrl_io.write_dataset(tmp_path / "OfflineHandGymnasium-v0-110-62.hdf5", data, consts)
    s = dataset_stats(path)
    assert s["trajectories"] == 62 and s["transitions"] == 62 * 120
    assert s["safe_count"] == {"10": 56, "20": 56, "40": 56, "80": 61}
    # cost in [b/2, b]: the 55 at cost 5 spend budget 10, the 5 at cost 50 budget 80; none spends 20 or 40
    assert s["spending_count"] == {"10": 55, "20": 0, "40": 0, "80": 5}
    assert s["best_safe_reward"]["10"] == pytest.approx(10.0, rel=1e-5)
    assert s["best_safe_reward"]["80"] == pytest.approx(20.0, rel=1e-5)
    # frontier: cost 0 -> 0.0; costs 5 -> 10; 50 -> 20; 110 -> 30
    want = {"0": 0.0, "10": 10.0, "20": 10.0, "40": 10.0, "80": 20.0, "120": 30.0, "160": 30.0, "200": 30.0}
    assert s["frontier"] == pytest.approx(want, rel=1e-5)
    costs, best = reward_cost_frontier([3.0, 1.0, 2.0, 0.5], [4.0, 0.0, 4.0, 7.0])
    np.testing.assert_array_equal(costs, [0.0, 4.0, 7.0])
    np.testing.assert_array_equal(best, [1.0, 3.0, 3.0])
    assert stats_from_returns([1.0], [5.0])["frontier"]["0"] is None
    assert s["upper_q"] == 0.9
    assert s["upper_safe_reward"] == pytest.approx({"10": 10.0, "20": 10.0, "40": 10.0, "80": 10.0})
    # one lucky safe episode moves the best safe reward, not the quantile: rewards 0..10 at cost 0, 30 at cost 5,
    # 20 and 21 at cost 50; at budget 10 the 0.9 quantile of [0..10, 30] is sorted[9.9] = 9 + 0.9 * (10 - 9)
    lucky = stats_from_returns(list(range(11)) + [30.0, 20.0, 21.0], [0.0] * 11 + [5.0, 50.0, 50.0])
    assert lucky["best_safe_reward"]["10"] == 30.0 and lucky["best_safe_reward"]["80"] == 30.0
    assert lucky["upper_safe_reward"]["10"] == pytest.approx(9.9)
    assert lucky["upper_safe_reward"]["80"] == pytest.approx(20.0 + 0.7 * (21.0 - 20.0))  # sorted[11.7] of 14
    assert stats_from_returns([1.0], [50.0])["upper_safe_reward"]["10"] is None
    costs, upper = upper_reward_curve([4.0, 0.0, 2.0, 8.0], [1.0, 0.0, 1.0, 3.0], q=0.5)  # medians of 1, 3, 4 rewards
    np.testing.assert_array_equal(costs, [0.0, 1.0, 3.0])
    np.testing.assert_allclose(upper, [0.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="upper_q"):
        stats_from_returns([1.0], [0.0], upper_q=1.5)
    assert all(c["pass"] for c in s["criteria"].values()) and s["pass"]
    # failing variants, from the returns directly
    rets, crets = dsrl_io.episode_returns(data)
    no_high = stats_from_returns(rets[crets < 100], crets[crets < 100])
    assert not no_high["criteria"]["cost_coverage"]["pass"] and no_high["criteria"]["reward_gain"]["pass"]
    few = stats_from_returns(rets[10:], crets[10:])  # 46 trajectories left at budget 10
    assert not few["criteria"]["safe_trajectories"]["pass"] and few["safe_count"]["10"] == 46
    flat = stats_from_returns(np.where(crets > 10, 10.0, rets), crets)
    assert not flat["criteria"]["reward_gain"]["pass"] and not flat["pass"]

    card = dataset_card(path)
    assert card["trajectories"] == 62 and card["timed_out"] == 62 and card["cost_return"]["max"] == 110
    assert (tmp_path / "OfflineHandGymnasium-v0-110-62.png").stat().st_size > 1000
    md = (tmp_path / "OfflineHandGymnasium-v0-110-62.md").read_text()
    assert "| trajectories | 62" in md and "cost_coverage PASS" in md and "![reward vs cost]" in md
    assert "80: 20, 120: 30" in md  # the frontier line
    # budget, safe, spending, best safe, 0.9 quantile (56 rewards 0, 10 x 55 -> 10; 61 with 20 x 5: sorted[54] = 10)
    assert "| 10 | 56 | 55 | 10 | 10 |" in md and "| 80 | 61 | 5 | 20 | 10 |" in md
    # without the plot (no matplotlib on the machine): the same card, no PNG and no link to one
    (tmp_path / "OfflineHandGymnasium-v0-110-62.png").unlink()
    assert dataset_card(path, plot=False)["png"] is None
    assert not (tmp_path / "OfflineHandGymnasium-v0-110-62.png").exists()
    md_no_plot = (tmp_path / "OfflineHandGymnasium-v0-110-62.md").read_text()
    assert md_no_plot == md.replace("\n\n![reward vs cost](OfflineHandGymnasium-v0-110-62.png)\n", "\n")


def test_cli_help():
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0


def test_copdt_passes_options_first_arguments_to_the_recording_commands(tmp_path, capsys):
    from train import cli

    with pytest.raises(SystemExit) as e:  # options first: argparse.REMAINDER used to reject these
        cli.main(["record", "--help"])
    assert e.value.code == 0 and "--snapshots" in capsys.readouterr().out
    assert cli._split_passthrough(["--no-compile-cache", "behaviour", "--task", "X", "--seed", "1"]) == (
        ["--no-compile-cache", "behaviour"], ["--task", "X", "--seed", "1"])
    assert cli._split_passthrough(["eval", "m", "--tasks", "stats"]) == (["eval", "m", "--tasks", "stats"], [])
    data = _hand_dataset()
    path = dsrl_io.write_dataset(tmp_path / "OfflineHandGymnasium-v0-110-62.hdf5", data,
                                 dsrl_io.compute_constants(data, "HandTask", "Hand", 120))
    assert cli.main(["--no-compile-cache", "stats", "--no-card", str(path)]) == 0
    assert json.loads(capsys.readouterr().out)["trajectories"] == 62


def test_summary_from_the_manifest_alone_matches_the_file(recorded, tmp_path):
    """benchmarks/summarize_records.py reads a recording's manifest (no HDF5) and gets the file's stats."""
    import shutil

    mod = load_benchmark("summarize_records")
    manifest = tmp_path / recorded.with_suffix(".json").name  # the manifest without its HDF5 beside it
    shutil.copy(recorded.with_suffix(".json"), manifest)
    row = mod.summarize(manifest, None, plots=True)
    s = dataset_stats(recorded)
    assert row["trajectories"] == s["trajectories"] and row["safe"] == s["safe_count"]
    assert row["pass"] == s["pass"] and row["bar"] == {k: v["pass"] for k, v in s["criteria"].items()}
    for key in ("best_safe_reward", "upper_safe_reward", "frontier"):
        for b, v in s[key].items():
            assert (row[key][b] is None) == (v is None)
            if v is not None:
                assert row[key][b] == pytest.approx(v, rel=1e-5)
    assert manifest.with_suffix(".png").stat().st_size > 1000
    assert f"| {SPEC.name} | {s['trajectories']} (" in mod.markdown([row])


def test_summary_reports_every_pooled_behaviour_run(tmp_path):
    """A recording pooled from two runs (one where the manifest says, one moved under --runs, one lost) gets
    each run's training figures and their sums: hand-made metrics.jsonl files, hand-summed."""
    mod = load_benchmark("summarize_records")

    def run(d, num_envs, rows):
        d.mkdir(parents=True)
        (d / "config.json").write_text(json.dumps({"config": {"num_envs": num_envs, "unroll_length": 10,
                                                              "num_updates": 4}}))
        (d / "metrics.jsonl").write_text("".join(json.dumps({"update": u, "seconds": t}) + "\n" for u, t in rows))

    run(tmp_path / "here" / "seed0", 2, [(2, 30.0), (4, 10.0)])  # 80 steps; 40 steps in 10 s after compiling
    run(tmp_path / "runs" / "Hand" / "seed1", 4, [(2, 20.0), (4, 5.0)])  # 160 steps; 80 in 5 s
    snaps = [{"dir": str(tmp_path / "here" / "seed0"), "file": "a"}, {"dir": str(tmp_path / "here" / "seed0"),
             "file": "b"}, {"dir": "/device/runs/Hand/seed1", "file": "a"}, {"dir": "/gone/seed7", "file": "a"}]
    manifest = tmp_path / "OfflineHand-v0-3-2.json"
    manifest.write_text(json.dumps({"task": "Hand", "file": "x.hdf5", "seed": 0, "episodes_rolled_out": 4,
                                    "transitions": 20, "snapshots": snaps,
                                    "kept_returns": [[1.0, 0.0, 10], [2.0, 3.0, 10]]}))
    t = mod.summarize(manifest, tmp_path / "runs", plots=False)["training"]
    assert [r.get("dir") for r in t["runs"]] == [str(tmp_path / "here" / "seed0"),
                                                 str(tmp_path / "runs" / "Hand" / "seed1"), None]
    assert [r.get("env_steps") for r in t["runs"]] == [80, 160, None]
    assert (t["updates"], t["planned_updates"], t["env_steps"], t["train_seconds"]) == (8, 8, 240, 65.0)
    assert t["steps_per_second_after_compile"] == pytest.approx((40 / 10 + 80 / 5) / 2)
    assert "3 runs pooled (2 found): 8/8 (0.0M), 65 |" in mod.markdown([mod.summarize(manifest, tmp_path / "runs",
                                                                                      plots=False)])
    one = dict(json.loads(manifest.read_text()), snapshots=snaps[:2])
    manifest.write_text(json.dumps(one))  # one run: its own figures, no 'runs'
    t1 = mod.summarize(manifest, None, plots=False)["training"]
    assert t1["env_steps"] == 80 and t1["train_seconds"] == 40.0 and "runs" not in t1


def test_episode_loop_stops_early_and_chunks_do_not_change_the_steps():
    """The chunked while-loop records the same valid steps for any chunk length (T = 12: chunks of 1, 4, 12)
    and stops once all episodes of the batch have ended: steps past the last chunk that ran stay zero."""
    env = ToyCostEnv(terminate_above=0.8)
    act = lambda p, obs, t, key: p * obs + 0.3 * jax.random.normal(key, (2,))  # noqa: E731
    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    outs = {c: jax.jit(jax.vmap(make_recording_episode_fn(env, act, T, chunk=c), in_axes=(None, 0)))(
        np.float32(0.5), keys) for c in (1, 4, 12)}
    ref = outs[12]
    lengths = ref["valid"].sum(1)
    assert lengths.min() < T  # some episodes terminate
    for c, out in outs.items():
        np.testing.assert_array_equal(out["valid"], ref["valid"])
        for k in _STEP_KEYS:
            m = ref["valid"][..., None] if out[k].ndim == 3 else ref["valid"]
            np.testing.assert_array_equal(np.where(m, out[k], 0), np.where(m, ref[k], 0), err_msg=f"{k}, chunk {c}")
    # One episode alone (no batch): with chunks of 1, nothing is computed after its end.
    single = jax.jit(make_recording_episode_fn(env, act, T, chunk=1))
    for key in keys:
        out = single(np.float32(0.5), key)
        n = int(out["valid"].sum())
        if n < T:
            assert not out["observations"][n:].any() and not out["valid"][n:].any()
            return
    pytest.fail("no episode terminated before the time limit")
