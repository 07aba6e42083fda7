"""Budget-spending episodes of a recording (`train.record.SpendSwitch`): the spender acts while the episode's
cost is below its allowance, then the snapshot (or, at "end", takes the last steps); hand-computed cost
returns on the toy task, the plain episodes unchanged, the manifest, the recipe, and the refusals."""

import json

import jax
import numpy as np
import pytest

from _toy_env import toy_spec
from train import networks as nets
from train.record import SpendSwitch, main, rollout_snapshots
from train.snapshots import save_snapshot

T = 12
SPEC = toy_spec(episode_length=T, name="ToySpend")  # cost 1 when a0 > 0.5, no termination


def write_constant_agent(directory, a0: float, update: int = 0, config=None, task=SPEC.name, sizes=(2, 2)):
    """A snapshot whose deterministic action is (tanh(a0), 0) whatever the observation: zero kernels, the
    output bias set."""
    obs_size, act_size = sizes
    networks = nets.make_networks(obs_size, act_size, (4,), "tanh")
    actor = networks.init(jax.random.PRNGKey(update))["actor"]
    actor["mean"] = jax.tree.map(np.zeros_like, actor["mean"])
    last = sorted(actor["mean"]["params"])[-1]
    actor["mean"]["params"][last]["bias"] = np.array([a0] + [0.0] * (act_size - 1), np.float32)
    norm = nets.normaliser_init(obs_size)
    meta = {"task": task, "update": update, "observation_size": obs_size, "action_size": act_size, "hidden_sizes": [4],
            "activation": "tanh", "obs_clip": 10.0, "episode_length": T}
    if config is not None:
        meta["config"] = config
    save_snapshot(directory, jax.device_get({"actor": actor, "obs_norm": {
        "mean": norm.mean, "var": norm.var, "count": norm.count}}), meta)


def _spender_file(runner_dir):
    return sorted(runner_dir.glob("snapshot_*.npz"))[0]


def test_spending_episodes_cost_their_allowance_and_plain_ones_do_not_change(tmp_path_factory):
    root = tmp_path_factory.mktemp("spend_exact")
    write_constant_agent(root / "safe", -3.0)    # a0 = tanh(-3): never costs
    write_constant_agent(root / "runner", 3.0)   # a0 = tanh(3) > 0.5: costs 1 every step
    spend = SpendSwitch(_spender_file(root / "runner"), episodes=4, allowance_max=6.0)
    first, cap = spend.schedule(2, T)
    np.testing.assert_array_equal(first, [0] * 6)
    np.testing.assert_allclose(cap, [0, 0, 1.5, 3.0, 4.5, 6.0])
    kw = dict(episodes_per_snapshot=2, noise_levels=(0.0,), verbose=False)
    plain, info_plain, _, _ = rollout_snapshots(SPEC, root / "safe", **kw)
    mixed, info, _, _ = rollout_snapshots(SPEC, root / "safe", spend=spend, **kw)
    assert info == [(0, 0, e) for e in range(6)] and info[:2] == info_plain
    for a, b in zip(plain, mixed[:2]):  # the plain episodes are the same with or without the spender
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    # the spender costs 1 a step, so it acts for ceil(b) steps; the safe agent never costs
    assert [float(t["costs"].sum()) for t in mixed] == [0, 0, 2, 3, 5, 6]
    for t, n in zip(mixed[2:], (2, 3, 5, 6)):
        assert t["rewards"].shape == (T,)
        np.testing.assert_allclose(t["actions"][:n, 0], np.tanh(3.0), rtol=1e-6)
        np.testing.assert_allclose(t["actions"][n:, 0], np.tanh(-3.0), rtol=1e-6)


def test_a_final_sprint_takes_the_last_steps(tmp_path):
    # --spend-at end: the safe agent acts, the spender takes the last ceil(b) steps (no hand-over back).
    write_constant_agent(tmp_path / "safe", -3.0)
    write_constant_agent(tmp_path / "runner", 3.0)
    spend = SpendSwitch(_spender_file(tmp_path / "runner"), episodes=3, allowance_max=7.5, at="end")
    first, cap = spend.schedule(1, T)
    np.testing.assert_array_equal(first, [0, T - 3, T - 5, T - 8])  # ceil(2.5), ceil(5), ceil(7.5)
    assert cap[0] == 0 and np.isinf(cap[1:]).all()
    trajs, _, _, _ = rollout_snapshots(SPEC, tmp_path / "safe", spend=spend, episodes_per_snapshot=1,
                                       noise_levels=(0.0,), verbose=False)
    assert [float(t["costs"].sum()) for t in trajs] == [0, 3, 5, 8]
    for t, n in zip(trajs[1:], (3, 5, 8)):
        np.testing.assert_allclose(t["actions"][:T - n, 0], np.tanh(-3.0), rtol=1e-6)
        np.testing.assert_allclose(t["actions"][T - n:, 0], np.tanh(3.0), rtol=1e-6)
    with pytest.raises(ValueError, match="'start' or 'end'"):
        SpendSwitch(spend.spender, 3, 7.5, at="middle")


def test_record_cli_writes_the_spender_into_the_manifest(tmp_path, monkeypatch):
    write_constant_agent(tmp_path / "safe", -3.0)
    write_constant_agent(tmp_path / "runner", 3.0)
    runner = _spender_file(tmp_path / "runner")
    import train.record as rec
    monkeypatch.setattr(rec, "task_spec_or_exit", lambda parser, task, options: SPEC)
    argv = ["--task", SPEC.name, "--snapshots", str(tmp_path / "safe"), "--out", str(tmp_path / "data"),
            "--episodes-per-snapshot", "2", "--noise-levels", "0", "--grid", "4,4", "--no-plot",
            "--spend-with", str(runner), "--spend-episodes", "3", "--spend-max", "9", "--spend-at", "start"]
    assert main(argv) == 0
    manifest = json.loads(next((tmp_path / "data").glob("*.json")).read_text())
    spend = manifest["spend"]
    assert (spend["episodes"], spend["allowance_max"], spend["at"]) == (3, 9.0, "start")
    assert manifest["spend"]["spender"]["file"] == runner.name and len(manifest["spend"]["spender"]["sha256"]) == 64
    assert manifest["episodes_rolled_out"] == 5
    assert sorted(r[1] for r in manifest["kept_returns"]) == [0, 0, 3, 6, 9]


def test_spenders_that_cannot_act_are_refused(tmp_path):
    write_constant_agent(tmp_path / "safe", -3.0)
    write_constant_agent(tmp_path / "saute", 3.0, config={"saute_budget_max": 50.0})
    write_constant_agent(tmp_path / "other", 3.0, task="ToyOther")
    kw = dict(episodes_per_snapshot=1, noise_levels=(0.0,), verbose=False)
    with pytest.raises(ValueError, match="a Sauté or speed-commanded agent"):
        rollout_snapshots(SPEC, tmp_path / "safe", spend=SpendSwitch(_spender_file(tmp_path / "saute"), 2, 5.0), **kw)
    with pytest.raises(ValueError, match="its task is 'ToyOther', not 'ToySpend' nor another version of it"):
        rollout_snapshots(SPEC, tmp_path / "safe", spend=SpendSwitch(_spender_file(tmp_path / "other"), 2, 5.0), **kw)
    with pytest.raises(FileNotFoundError, match="nowhere.npz"):
        rollout_snapshots(SPEC, tmp_path / "safe", spend=SpendSwitch(tmp_path / "nowhere.npz", 2, 5.0), **kw)
    with pytest.raises(ValueError, match="allowance > 0"):
        rollout_snapshots(SPEC, tmp_path / "safe", spend=SpendSwitch(_spender_file(tmp_path / "safe"), 2, 0.0), **kw)


def test_a_spending_recordings_recipe_regenerates_it(tmp_path):
    from train import regenerate as rg
    from train.record import record

    write_constant_agent(tmp_path / "safe", -3.0)
    write_constant_agent(tmp_path / "runner", 3.0)
    spend = SpendSwitch(_spender_file(tmp_path / "runner"), episodes=3, allowance_max=6.0, at="end")
    direct = record(SPEC, tmp_path / "safe", tmp_path / "direct", episodes_per_snapshot=2, noise_levels=(0.0, 0.3),
                    grid=(4, 4), spend=spend, card=False, verbose=False)
    kept = tmp_path / "kept"  # the kept-run layout: the snapshots, and the spender in kept/spender/
    (kept / rg.SPENDER_DIR).mkdir(parents=True)
    for f in (tmp_path / "safe").glob("snapshot_*"):
        (kept / f.name).write_bytes(f.read_bytes())
    manifest = direct.with_suffix(".json")
    with pytest.raises(ValueError, match="the spender snapshot_0000000.npz .* is not in"):
        rg.recipe_from_manifest(manifest, kept, recorded_on="")
    for f in (tmp_path / "runner").glob("snapshot_*"):
        (kept / rg.SPENDER_DIR / f.name).write_bytes(f.read_bytes())
    assert rg.main([str(kept), "--recipe-from", str(manifest)]) == 0
    recipe = rg.load_recipe(kept)
    assert recipe.spend == {"spender": "spender/snapshot_0000000.npz", "episodes": 3, "allowance_max": 6.0,
                            "at": "end"}
    assert f" --spend-with {kept}/spender/snapshot_0000000.npz --spend-episodes 3 --spend-max 6 --spend-at end" in \
        rg.record_command(kept, recipe)
    path, report = rg.regenerate(kept, tmp_path / "again", task=SPEC, plot=False, verbose=False)
    assert report["same_file"] and report["safe"] == recipe.bar["safe"]
    assert json.loads(path.with_suffix(".json").read_text())["spend"]["spender"]["sha256"] == \
        json.loads(manifest.read_text())["spend"]["spender"]["sha256"]
    bad = {**rg.recipe_dict(recipe),
           "spend": {"spender": "spender/x.npz", "episodes": 2, "allowance_max": 6, "at": "middle"}}
    (kept / rg.RECIPE_FILE).write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="key 'spend'"):
        rg.load_recipe(kept)


def test_a_runner_of_another_version_of_the_task_can_spend(tmp_path):
    # V0 and V1 of a velocity task share the robot and the observation and differ in the cost only.
    import types

    import envs
    from train.record import load_spender

    write_constant_agent(tmp_path / "v1", 3.0, task="HalfCheetahVelocityV1", sizes=(17, 6))
    write_constant_agent(tmp_path / "hopper", 3.0, task="HopperVelocityV1", sizes=(17, 6))
    sizes = types.SimpleNamespace(observation_size=17, action_size=6)  # the checks need no MJX env
    (networks, clip), (actor, norm) = load_spender(SpendSwitch(_spender_file(tmp_path / "v1"), 2, 5.0),
                                                   envs.spec("HalfCheetahVelocityV0"), sizes)
    assert clip == 10.0 and norm.mean.shape == (17,)
    with pytest.raises(ValueError, match="'HopperVelocityV1', not 'HalfCheetahVelocityV0'"):
        load_spender(SpendSwitch(_spender_file(tmp_path / "hopper"), 2, 5.0), envs.spec("HalfCheetahVelocityV0"),
                     sizes)
