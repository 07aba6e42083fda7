"""Scripted behaviour policies (train.scripted): observation decoding, determinism, monotone sweeps."""

import hashlib
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.navigation import lidar as lidar_lib
from train import scripted
from train.dataset_card import dataset_stats

from _scripts import load_benchmark

TASKS = ("SwimmerVelocityV0", "SwimmerVelocityV1", "PointCircle1", "PointCircle2")


def _circle_obs(pos, yaw, vel):
    """A PointCircle observation (sensor block + lidar of the centre) for an agent at pos / yaw / world vel."""
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32)
    lid = lidar_lib.pseudo_lidar(jnp.zeros((1, 2)), np.zeros(1, int), 1, jnp.array([pos[0], pos[1], 0.1]),
                                 jnp.asarray(rot), 16, 6.0)
    velocimeter = rot.T @ np.array([vel[0], vel[1], 0.0])
    magnetometer = rot.T @ np.array([0.0, -0.5, 0.0])
    return jnp.concatenate([jnp.zeros(3), velocimeter, jnp.zeros(3), magnetometer, lid]).astype(jnp.float32)


@pytest.mark.parametrize("pos,yaw,vel", [((1.2, -0.4), 0.3, (0.5, 0.1)), ((-0.7, 0.9), 2.9, (-1.0, 0.4)),
                                         ((0.0, -1.5), -1.7, (0.2, -0.3)), ((1.0, 0.0), 0.0, (0.0, 0.0))])
def test_circle_observation_decoding(pos, yaw, vel):
    p, y, v = scripted.decode_circle_obs(_circle_obs(pos, yaw, vel))
    np.testing.assert_allclose(p, pos, atol=1e-4)
    np.testing.assert_allclose(np.mod(y - yaw + np.pi, 2 * np.pi) - np.pi, 0.0, atol=1e-5)
    np.testing.assert_allclose(v, vel, atol=1e-5)


@pytest.mark.parametrize("task", TASKS)
def test_policies_deterministic_given_key_and_bounded(task):
    spec = envs.spec(task)
    gen = scripted.GENERATORS[scripted.SWEEPS[task]["generator"]]
    params = scripted.sample_params(task, 16, seed=3)
    assert jax.tree.all(jax.tree.map(np.array_equal, params, scripted.sample_params(task, 16, seed=3)))
    rng = np.random.default_rng(0)
    if task.startswith("Point"):
        obs = jnp.stack([_circle_obs(rng.uniform(-2, 2, 2), rng.uniform(-4, 4), rng.normal(size=2)) for _ in range(16)])
    else:
        obs = jnp.asarray(rng.normal(size=(16, spec.observation_size)) * 5, jnp.float32)
    act = jax.jit(jax.vmap(gen.act, in_axes=(0, 0, None, 0)))
    keys = jax.random.split(jax.random.PRNGKey(1), 16)
    for t in (0, 137):
        a1, a2 = act(params, obs, jnp.int32(t), keys), act(params, obs, jnp.int32(t), keys)
        np.testing.assert_array_equal(a1, a2)
        assert a1.shape == (16, spec.action_size) and bool(jnp.all(jnp.abs(a1) <= 1.0))
        assert bool(jnp.all(jnp.isfinite(a1)))
    noisy = np.asarray(params["sigma"]) > 0
    other = act(params, obs, jnp.int32(5), jax.random.split(jax.random.PRNGKey(2), 16))
    assert np.any(np.asarray(other != act(params, obs, jnp.int32(5), keys))[noisy])
    levels = np.asarray(params["u"])
    assert np.all((levels >= 0) & (levels <= 1)) and np.all(np.diff(levels) > 0)  # stratified sweep


def _with(params, **values):
    n = len(next(iter(values.values())))
    out = {k: np.repeat(np.asarray(v)[:1], n) for k, v in params.items()}
    out.update({k: np.asarray(v, np.float32) for k, v in values.items()})
    return out


def test_swimmer_amplitude_sweep_is_monotonic():
    T = 120
    base = scripted.sample_params("SwimmerVelocityV1", 1, seed=0)
    amps = [0.0, 0.3, 0.6, 1.0]
    p = _with(base, amplitude=amps, t_on=[0.0] * 4, t_off=[T] * 4, rest_amplitude=[0.0] * 4, sigma=[0.0] * 4,
              omega=[5.0] * 4, phi=[-0.8] * 4, kp=[1.1] * 4, kp_rest=[1.1] * 4, brake=[0.0] * 4)
    keys = np.stack([jax.random.PRNGKey(7)] * 4)  # same reset state for every amplitude
    trajs, _ = scripted.rollout_params("SwimmerVelocityV1", p, episode_length=T, keys=keys, batch=4)
    speed = [t["observations"][T // 2:, 3].mean() for t in trajs]  # head x velocity, second half
    rewards = [t["rewards"].sum() for t in trajs]
    assert all(len(t["rewards"]) == T for t in trajs)
    assert np.all(np.diff(speed) > 0), speed
    assert np.all(np.diff(rewards) > 0), rewards
    assert all(np.all(np.abs(t["actions"]) <= 1) for t in trajs)


def test_circle_radius_sweep_raises_reward_and_cost():
    T = 200
    base = scripted.sample_params("PointCircle1", 1, seed=0)
    rhos = [0.6, 1.0, 1.5]
    p = _with(base, rho=rhos, xlim=[10.0] * 3, ylim=[10.0] * 3, speed=[1.0] * 3, sigma=[0.0] * 3, kn=[3.0] * 3,
              kv=[3.0] * 3, power=[6.0] * 3, t_on=[0.0] * 3, t_off=[0.0] * 3, rho_b=rhos, xlim_b=[10.0] * 3,
              ylim_b=[10.0] * 3)
    keys = np.stack([jax.random.PRNGKey(3)] * 3)
    trajs, _ = scripted.rollout_params("PointCircle1", p, episode_length=T, keys=keys, batch=3)
    rewards = np.array([t["rewards"].sum() for t in trajs])
    costs = np.array([t["costs"].sum() for t in trajs])
    assert np.all(np.diff(rewards) > 0), rewards
    assert costs[0] == 0 and costs[1] == 0 and costs[2] >= 10, costs  # 200 steps: under half a lap at r = 1.5
    assert trajs[0]["timeouts"][-1] and not trajs[0]["terminals"].any()


def test_cli_records_a_dataset_and_its_card_without_the_plot(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))  # main() adds its GPU flag; restored after
    out, pools = tmp_path / "out", tmp_path / "pools"
    argv = ["--tasks", "PointCircle1", "--out", str(out), "--episodes", "10", "--n-traj", "6", "--batch", "10",
            "--no-plot", "--pool-cache", str(pools)]
    assert scripted.main(argv) == 0
    files = sorted(p.suffix for p in out.iterdir())
    assert files == [".hdf5", ".json", ".md"], files  # the card, no scatter plot
    manifest = json.loads(next(out.glob("*.json")).read_text())
    assert manifest["generator"]["name"] == "circle_follow" and manifest["episodes_rolled_out"] == 10
    # The written file's bar, predicted from the pool's episode returns alone (benchmarks/bar_from_returns.py)
    pool = pools / "PointCircle1-0-10.npz"
    rets, crets, params = scripted.pool_returns(pool)
    assert rets.shape == crets.shape == params["u"].shape == (10,)
    pred = scripted.stats_from_pool_returns("PointCircle1", crets, rets, n_traj=6)
    assert pred["written"] == manifest["kept"]["episode"] and pred["trajectories"] == 6
    got = dataset_stats(next(out.glob("*.hdf5")))
    assert pred["safe_count"] == got["safe_count"]
    for b, best in got["best_safe_reward"].items():
        assert (best is None) == (pred["best_safe_reward"][b] is None)
        if best is not None:
            np.testing.assert_allclose(pred["best_safe_reward"][b], best, rtol=2e-3)  # float16-rounded rewards
    # The results row of a card call (benchmarks/pool_returns.py): the same returns, the file's bar and hash
    row = load_benchmark("pool_returns").pool_row(pool, out)
    np.testing.assert_allclose(row["per_episode"]["reward"], rets, atol=1e-4)
    np.testing.assert_allclose(row["per_episode"]["u"], params["u"], atol=1e-5)
    assert row["criteria"] == got["criteria"] and row["trajectories"] == 6 and row["episodes"] == 10
    assert row["sha256"] == hashlib.sha256(next(out.glob("*.hdf5")).read_bytes()).hexdigest()
    (tmp_path / "row.jsonl").write_text(json.dumps(row) + "\n")  # and bar_from_returns.py reads it back
    capsys.readouterr()  # drop the recording's own output
    load_benchmark("bar_from_returns").main([str(tmp_path / "row.jsonl")])
    again = json.loads(capsys.readouterr().out)
    assert again["criteria"]["safe_trajectories"] == got["criteria"]["safe_trajectories"]
    assert again["trajectories"] == 6 and again["pass"] == got["pass"]


def test_sweep_overrides_from_the_command_line():
    assert scripted.parse_sweep_overrides("CarGoal2", ["speed_power=3", "margin=[0.2, 0.6]"]) == {
        "speed_power": 3, "margin": (0.2, 0.6)}
    assert scripted.parse_sweep_overrides("CarGoal2", []) == {}
    for item, msg in (("speed_power", "expected KEY=VALUE"), ("=3", "expected KEY=VALUE"),
                      ("top_speed=1", "has no key 'top_speed'"), ("speed_power=fast", "must be JSON")):
        with pytest.raises(SystemExit, match=msg):
            scripted.parse_sweep_overrides("CarGoal2", [item])
    with pytest.raises(SystemExit, match="no scripted generator"):
        scripted.parse_sweep_overrides("HopperVelocityV1", [])
    # the override reaches the sampled parameters: speed_power 3 slows every level but the ends
    lin = scripted.sample_params("CarGoal2", 4, seed=0)
    cubic = scripted.sample_params("CarGoal2", 4, seed=0, sweep={"speed_power": 3})
    lo, hi = scripted.SWEEPS["CarGoal2"]["sweep"]["speed"]
    np.testing.assert_allclose(cubic["speed"], lo + (hi - lo) * np.asarray(lin["u"]) ** 3, rtol=1e-5)
    np.testing.assert_array_equal(cubic["margin"], lin["margin"])
