"""PPO-Lagrangian behaviour agent: PID multiplier, cost-limit schedule, GAE, a short toy training run and
its snapshot files."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _toy_env import toy_spec
from train import snapshots
from train.lagrangian import cost_limit_schedule, pid_init, pid_update
from train.networks import Normaliser
from train.ppo_config import (PPOLagConfig, changed_env_options, config_from_args, make_arg_parser, resolve_task,
                              task_config)
from train.ppo_losses import compute_gae
from train.ppo_lagrangian import main, make_train, train_behaviour

GAINS = dict(kp=0.05, ki=0.005, kd=0.1)


def test_pid_update_hand_computed():
    s = pid_init()
    # e=20: integral 20, diff relu(20-0)=20 -> 0.05*20 + 0.005*20 + 0.1*20 = 3.1
    s = pid_update(s, 30.0, 10.0, **GAINS)
    assert float(s.lagrangian) == pytest.approx(3.1, abs=1e-6) and float(s.integral) == pytest.approx(20.0)
    # e=15: integral 35, diff relu(15-20)=0 -> 0.75 + 0.175 = 0.925
    s = pid_update(s, 25.0, 10.0, **GAINS)
    assert float(s.lagrangian) == pytest.approx(0.925, abs=1e-6) and float(s.integral) == pytest.approx(35.0)
    # e=-5: integral 30, diff 0 -> -0.25 + 0.15 = -0.1 -> projected to 0
    s = pid_update(s, 5.0, 10.0, **GAINS)
    assert float(s.lagrangian) == 0.0 and float(s.integral) == pytest.approx(30.0)
    assert float(s.prev_error) == pytest.approx(-5.0)
    # no finished episode: unchanged
    same = pid_update(s, 1000.0, 10.0, **GAINS, active=jnp.array(False))
    assert jax.tree.map(float, same) == jax.tree.map(float, s)
    # e=-40 from integral 30: integral relu(-10)=0
    s = pid_update(s, -30.0, 10.0, **GAINS)
    assert float(s.integral) == 0.0
    capped = pid_update(pid_init(), 1000.0, 0.0, **GAINS, lagrangian_max=2.0)
    assert float(capped.lagrangian) == 2.0


def test_pid_init_carries_the_multiplier_over_a_warm_start():
    """lagrangian_init = 31 with Ki = 0.005 seeds the integral at 6,200, so the multiplier continues from 31:
    at the limit (e = 0) it stays 31; at e = 20 it is 0.05*20 + 0.005*(6200+20) + 0.1*20 = 34.1."""
    s = pid_init(31.0, GAINS["ki"])
    assert float(s.lagrangian) == 31.0 and float(s.integral) == pytest.approx(6200.0)
    assert float(pid_update(s, 10.0, 10.0, **GAINS).lagrangian) == pytest.approx(31.0, rel=1e-6)
    assert float(pid_update(s, 30.0, 10.0, **GAINS).lagrangian) == pytest.approx(34.1, rel=1e-6)
    # Ki = 0: nothing to seed, the value lasts until the first measurement (e = 0: lambda 0)
    assert float(pid_update(pid_init(31.0, 0.0), 10.0, 10.0, kp=0.05, ki=0.0, kd=0.1).lagrangian) == 0.0
    assert float(pid_init().integral) == 0.0  # the default: a fresh run, as before
    with pytest.raises(ValueError, match="lagrangian_init and pid_ki must be >= 0"):
        pid_init(-1.0, GAINS["ki"])


def test_capped_pid_integral_does_not_wind_up():
    # 50 updates at cost 300 over a limit of 100 with lambda capped at 2: the integral stops at 2 / Ki = 400
    # (uncapped it would reach 50 * 200 = 10,000, lambda 50)
    s = pid_init()
    for _ in range(50):
        s = pid_update(s, 300.0, 100.0, **GAINS, lagrangian_max=2.0)
    assert float(s.lagrangian) == 2.0 and float(s.integral) == pytest.approx(400.0)
    # the cost falls to 0: e = -100, integral 300, lambda relu(0.05 * -100 + 0.005 * 300 + 0) = 0 at once,
    # and the integral empties in three more updates; without the clamp lambda would stay at the cap
    s = pid_update(s, 0.0, 100.0, **GAINS, lagrangian_max=2.0)
    assert float(s.integral) == pytest.approx(300.0) and float(s.lagrangian) == 0.0
    for _ in range(3):
        s = pid_update(s, 0.0, 100.0, **GAINS, lagrangian_max=2.0)
    assert float(s.integral) == 0.0
    wound = pid_init()
    for _ in range(50):
        wound = pid_update(wound, 300.0, 100.0, **GAINS)
    wound = pid_update(wound, 0.0, 100.0, **GAINS)
    assert float(wound.integral) == pytest.approx(9900.0) and float(wound.lagrangian) == pytest.approx(44.5)


def _smoothed_pid_reference(costs, limits, kp, ki, kd, a_p, a_d):
    """Stooke et al.'s PID Lagrangian with EMA-smoothed P and D inputs, in plain Python floats."""
    lams, integral, prev_q, P, Q = [], 0.0, 0.0, None, None
    for c, d in zip(costs, limits):
        P = c if P is None else a_p * P + (1 - a_p) * c
        Q = c if Q is None else a_d * Q + (1 - a_d) * c
        integral = max(0.0, integral + c - d)
        q = Q - d
        lams.append(max(0.0, kp * (P - d) + ki * integral + kd * max(0.0, q - prev_q)))
        prev_q = q
    return lams


def test_smoothed_pid_matches_a_plain_reference_and_tames_noise():
    rng = np.random.default_rng(0)
    costs = rng.uniform(0.0, 600.0, 40)  # few long episodes per update: a noisy mean cost, on average 300
    limits = np.linspace(1000.0, 400.0, 40)  # always above it
    for a_p, a_d in ((0.0, 0.0), (0.5, 0.9), (0.9, 0.0)):
        s, got = pid_init(), []
        for c, d in zip(costs, limits):
            s = pid_update(s, float(c), float(d), **GAINS, p_smoothing=a_p, d_smoothing=a_d)
            got.append(float(s.lagrangian))
        assert got == pytest.approx(_smoothed_pid_reference(costs, limits, **GAINS, a_p=a_p, a_d=a_d), abs=1e-4)
    raw = _smoothed_pid_reference(costs, limits, **GAINS, a_p=0.0, a_d=0.0)
    smooth = _smoothed_pid_reference(costs, limits, **GAINS, a_p=0.5, a_d=0.9)
    # unsmoothed, the derivative term alone lifts lambda far below the limit (jumps of hundreds of cost
    # units x Kd 0.1); with alpha_d 0.9 the spikes shrink about fivefold
    assert max(raw) > 20.0 and max(smooth) < 0.25 * max(raw)
    with pytest.raises(ValueError, match="pid_d_smoothing"):
        pid_update(pid_init(), 1.0, 0.0, **GAINS, d_smoothing=1.0)


def _dsrl_scheduler(epoch, epoch_start, epoch_end, cost_start, cost_end):
    # DSRL's cost_limit_scheduler, verbatim formula.
    x = min(max(0, epoch - epoch_start), epoch_end - epoch_start)
    return cost_start - x * (cost_start - cost_end) / (epoch_end - epoch_start)


def test_cost_limit_schedule_values():
    f = lambda u: float(cost_limit_schedule(u, start=150.0, end=5.0, start_update=200, end_update=1800))
    assert f(0) == 150.0 and f(200) == 150.0 and f(1800) == 5.0 and f(2000) == 5.0
    assert f(1000) == pytest.approx(77.5)  # 150 - 800 * 145 / 1600
    for u in (0, 137, 555, 1799, 1999):
        assert f(u) == pytest.approx(_dsrl_scheduler(u, 200, 1800, 150.0, 5.0), rel=1e-6)
    up = lambda u: float(cost_limit_schedule(u, start=20.0, end=300.0, start_update=0, end_update=10))
    assert up(5) == pytest.approx(160.0)  # increasing schedules (DSRL's Ant 20 -> 300) work too
    step = lambda u: float(cost_limit_schedule(u, start=100.0, end=0.0, start_update=5, end_update=5))
    assert (step(4), step(5)) == (100.0, 0.0)


def _gae_reference(r, v, v_next, term, done, gamma, lam):
    T, B = r.shape
    adv = np.zeros((T, B))
    for b in range(B):
        running = 0.0
        for t in reversed(range(T)):
            if done[t, b]:
                running = 0.0
            delta = r[t, b] + gamma * (0.0 if term[t, b] else v_next[t, b]) - v[t, b]
            running = delta + gamma * lam * running
            adv[t, b] = running
    return adv


def test_gae_matches_numpy_reference():
    rng = np.random.default_rng(0)
    T, B = 9, 4
    r, v, v_next = (rng.normal(size=(T, B)) for _ in range(3))
    done = rng.random((T, B)) < 0.3
    term = done & (rng.random((T, B)) < 0.5)  # the rest of the done steps are truncations
    adv, tgt = compute_gae(*(jnp.asarray(x, jnp.float32) for x in (r, v, v_next, term, done)), 0.97, 0.9)
    ref = _gae_reference(r, v, v_next, term, done, 0.97, 0.9)
    np.testing.assert_allclose(np.asarray(adv), ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(tgt), ref + v, rtol=1e-5, atol=1e-5)
    # one hand-worked step: T=1, not done -> r + gamma V' - V
    a1, _ = compute_gae(*(jnp.array([[x]]) for x in (1.0, 0.5, 2.0, 0.0, 0.0)), 0.9, 0.95)
    assert float(a1[0, 0]) == pytest.approx(1.0 + 0.9 * 2.0 - 0.5)


TOY = PPOLagConfig(num_envs=8, unroll_length=16, num_updates=100, num_minibatches=4, snapshot_every=10,
                   episode_length=16, hidden_sizes=(32, 32), learning_rate=1e-3,
                   # unconstrained (limit 100 > 16 steps) for 40 updates, then limit 0
                   cost_limit_start=100.0, cost_limit_end=0.0, schedule_start=0.4, schedule_end=0.4)


def test_toy_training_learns_obeys_the_limit_and_snapshots_round_trip(tmp_path):
    make_policy, params, history = train_behaviour(toy_spec(), tmp_path, TOY, seed=0, verbose=False)
    rew = [h["chunk/episode_reward"] for h in history]
    cost = [h["chunk/episode_cost"] for h in history]
    # chunk c holds updates 10c+1 .. 10c+10; a random policy earns ~4 per episode (max 16)
    assert rew[3] > rew[0] + 2.0, rew
    # limit 0 from update 41 on: lambda grows and pushes the cost return down
    assert cost[3] > 3.0 and cost[-1] < 0.7 * cost[3], cost
    assert history[3]["chunk/lagrangian"] == 0.0 and history[-1]["chunk/lagrangian"] > 0.5

    files = snapshots.list_snapshots(tmp_path)
    assert [f.name for f in files] == [f"snapshot_{u:07d}.npz" for u in range(0, 101, 10)]
    arrays, meta = snapshots.load_snapshot(files[-1])
    assert jax.tree.structure(arrays) == jax.tree.structure(params)
    assert all(jax.tree.leaves(jax.tree.map(lambda a, b: np.array_equal(a, b), arrays, params)))
    assert meta["update"] == 100 and meta["env_steps"] == 100 * 8 * 16 and meta["cost_limit"] == 0.0
    assert meta["config"]["cost_limit_start"] == 100.0 and meta["task"] == "ToyCost"
    # save -> load -> save gives the same files
    again = snapshots.save_snapshot(tmp_path / "copy", arrays, {k: v for k, v in meta.items()
                                                                if k not in ("format", "arrays")})
    assert again.read_bytes() == files[-1].read_bytes()
    assert json.loads(again.with_suffix(".json").read_text()) == meta
    with np.load(files[-1], allow_pickle=False) as f:
        assert "actor/mean/params/Dense_0/kernel" in f.files and "obs_norm/mean" in f.files
    # the saved policy acts
    a = make_policy(arrays["actor"], Normaliser(**arrays["obs_norm"]), jnp.zeros(2), jax.random.PRNGKey(0), 0.0)
    assert a.shape == (2,) and bool(jnp.all(jnp.abs(a) <= 1.0))


def test_make_train_is_pure_and_jittable():
    env = toy_spec().factory()
    cfg = dataclasses.replace(TOY, num_updates=4, snapshot_every=2)
    ts, metrics, snaps = jax.jit(make_train(env, cfg))(jax.random.PRNGKey(3))
    assert metrics["episode/reward"].shape == (2, 2)
    assert snaps["stats"]["update"].tolist() == [2, 4] and int(ts.update) == 4
    assert snaps["arrays"]["actor"]["log_std"].shape == (2, 2)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(metrics))


def test_rate_signal_moves_the_multiplier_before_any_episode_ends():
    """1,000-step episodes and two updates of 16 steps: no episode finishes, so the "episodes" signal leaves
    lambda at 0, while "rate" measures cost per step x 1,000 at every update. With limit 0 and a fresh PID
    (integral 0, previous error 0) the first update's lambda is (Kp + Ki + Kd) x signal, by hand."""
    cfg = dataclasses.replace(TOY, num_updates=2, snapshot_every=2, episode_length=1000,
                              cost_limit_start=0.0, cost_limit_end=0.0)
    env = toy_spec(episode_length=1000).factory()
    runs = {s: jax.jit(make_train(env, dataclasses.replace(cfg, lagrangian_signal=s)))(jax.random.PRNGKey(5))[1]
            for s in ("episodes", "rate")}
    episodes, rate = ({k: np.asarray(v).reshape(-1) for k, v in m.items()} for m in runs.values())
    assert episodes["episode/count"].tolist() == [0.0, 0.0] and episodes["lagrangian/lambda"].tolist() == [0.0, 0.0]
    # the first roll-out comes from the same parameters in both runs
    assert rate["rollout/cost_per_step"][0] == episodes["rollout/cost_per_step"][0] > 0.1
    np.testing.assert_allclose(rate["lagrangian/cost_signal"], rate["rollout/cost_per_step"] * 1000, rtol=1e-6)
    np.testing.assert_allclose(rate["lagrangian/lambda"][0],
                               (GAINS["kp"] + GAINS["ki"] + GAINS["kd"]) * rate["lagrangian/cost_signal"][0], rtol=1e-5)
    c1, c2 = rate["lagrangian/cost_signal"]  # second update: P on c2, the integral c1 + c2, D on the rise
    np.testing.assert_allclose(rate["lagrangian/lambda"][1], GAINS["kp"] * c2 + GAINS["ki"] * (c1 + c2)
                               + GAINS["kd"] * max(c2 - c1, 0.0), rtol=1e-5)
    # a warm start that takes up a multiplier of 31 (lagrangian_init): the same first roll-out, lambda 31 more
    seeded = jax.jit(make_train(env, dataclasses.replace(cfg, lagrangian_signal="rate", lagrangian_init=31.0)))(
        jax.random.PRNGKey(5))[1]
    np.testing.assert_allclose(np.asarray(seeded["lagrangian/lambda"]).reshape(-1)[0],
                               31.0 + (GAINS["kp"] + GAINS["ki"] + GAINS["kd"]) * c1, rtol=1e-5)
    with pytest.raises(ValueError, match="lagrangian_signal must be one of .*'episodes', 'rate'.* got 'steps'"):
        make_train(env, dataclasses.replace(cfg, lagrangian_signal="steps"))


def test_termination_penalty_reaches_the_reward_critic_only_at_terminations():
    """The penalty shapes the reward critic's targets at terminations (falls), never the episode returns;
    on a task that never terminates it changes nothing at all."""
    cfg = dataclasses.replace(TOY, num_updates=2, snapshot_every=2)

    def compiled(spec):  # the penalty enters the graph as an argument: one compilation serves 0 and 5
        env = resolve_task(spec)[1]
        train = jax.jit(lambda key, penalty: make_train(
            env, dataclasses.replace(cfg, termination_penalty=penalty))(key))
        return lambda penalty: train(jax.random.PRNGKey(4), jnp.float32(penalty))

    falls = compiled(toy_spec(terminate_above=0.6))
    _, m0, _ = falls(0.0)
    _, m1, _ = falls(5.0)
    # the first update's roll-out comes from the same parameters: identical (true) episode statistics
    for k in ("episode/reward", "episode/cost", "episode/count", "rollout/reward_per_step"):
        assert float(m0[k][0, 0]) == float(m1[k][0, 0]), k
    assert float(m0["episode/count"][0, 0]) > 0
    assert float(m1["loss/value_reward"][0, 0]) > float(m0["loss/value_reward"][0, 0]) + 1e-3
    never = compiled(toy_spec())
    (_, a, _), (_, b, _) = never(0.0), never(5.0)
    assert all(jax.tree.leaves(jax.tree.map(lambda x, y: bool(jnp.array_equal(x, y)), a, b)))


def test_config_cli_overrides_and_presets():
    args = make_arg_parser().parse_args(["--task", "X", "--out-dir", "o", "--num-envs", "64",
                                         "--hidden-sizes", "8,8", "--stagger-resets", "false",
                                         "--lagrangian-signal", "rate"])
    cfg = config_from_args(args, TOY)
    assert (cfg.num_envs, cfg.hidden_sizes, cfg.stagger_resets, cfg.lagrangian_signal) == (64, (8, 8), False, "rate")
    with pytest.raises(SystemExit):  # not a signal the multiplier knows
        make_arg_parser().parse_args(["--task", "X", "--out-dir", "o", "--lagrangian-signal", "steps"])
    assert cfg.num_updates == TOY.num_updates
    gpu = task_config(toy_spec(episode_length=500), "gpu")
    assert gpu.num_envs >= 1024 and gpu.episode_length == 500
    with pytest.raises(SystemExit):
        main(["--help"])


def test_env_options_from_the_command_line_reach_the_task():
    """--env-option KEY=VALUE (JSON values, else strings) overrides the task's options; unknown keys and
    malformed items are named in the error; config.json / manifests record the changed ones only."""
    import envs
    import mujoco

    args = make_arg_parser().parse_args(["--task", "PointGoal1", "--out-dir", "o", "--env-option", "solver=cg",
                                         "--env-option", "jacobian=sparse", "--env-option", "solver_iterations=50"])
    assert args.env_options == [("solver", "cg"), ("jacobian", "sparse"), ("solver_iterations", 50)]
    spec, env = resolve_task(args.task, dict(args.env_options))
    assert (env.mj_model.opt.solver, env.mj_model.opt.jacobian, env.mj_model.opt.iterations) == (
        mujoco.mjtSolver.mjSOL_CG, mujoco.mjtJacobian.mjJAC_SPARSE, 50)
    assert changed_env_options(spec) == {**envs.CPU_SAFE_SOLVER, "solver_iterations": 50}
    assert changed_env_options(envs.spec("PointGoal1")) == {}
    with pytest.raises(TypeError, match=r"unknown option\(s\) \['solvr'\]"):
        resolve_task("PointGoal1", {"solvr": "cg"})
    with pytest.raises(SystemExit):
        make_arg_parser().parse_args(["--task", "X", "--out-dir", "o", "--env-option", "solver"])
    with pytest.raises(SystemExit) as e:  # the command line names the bad option instead of a traceback
        main(["--task", "PointGoal1", "--out-dir", "o", "--env-option", "solvr=cg"])
    assert e.value.code == 2


def _run_files(directory):
    """{name: bytes} of a run's snapshot files, and its metrics rows without the timings."""
    files = {f.name: f.read_bytes() for f in sorted(directory.glob("snapshot_*"))}
    rows = [{k: v for k, v in json.loads(line).items() if k not in ("seconds", "steps_per_second")}
            for line in (directory / "metrics.jsonl").read_text().splitlines()]
    return files, rows


def test_a_stopped_and_resumed_run_writes_the_files_of_an_uninterrupted_one(tmp_path):
    """until_update stops with a checkpoint of the whole TrainState (networks, Adam moments, normaliser, PID,
    envs, key); resume=True goes on from it. The snapshots come out bit for bit those of one straight run."""
    from copdt_jax.checkpoint import CheckpointError

    cfg = dataclasses.replace(TOY, num_updates=6, snapshot_every=2)
    _, straight_params, straight_hist = train_behaviour(toy_spec(), tmp_path / "a", cfg, seed=1, verbose=False)
    _, _, first = train_behaviour(toy_spec(), tmp_path / "b", cfg, seed=1, verbose=False, until_update=2)
    assert [h["update"] for h in first] == [2]
    _, _, timed = train_behaviour(toy_spec(), tmp_path / "c", cfg, seed=1, verbose=False, time_limit_s=0.0)
    assert [h["update"] for h in timed] == [2]  # stops after the first chunk past the limit
    assert [f.name for f in snapshots.list_snapshots(tmp_path / "b")] == ["snapshot_0000000.npz",
                                                                          "snapshot_0000002.npz"]
    _, params, hist = train_behaviour(toy_spec(), tmp_path / "b", cfg, seed=1, verbose=False, resume=True)
    assert [h["update"] for h in hist] == [2, 4, 6]
    assert _run_files(tmp_path / "b") == _run_files(tmp_path / "a")
    assert all(jax.tree.leaves(jax.tree.map(np.array_equal, params, straight_params)))
    assert [h["chunk/episode_reward"] for h in hist] == [h["chunk/episode_reward"] for h in straight_hist]
    # a finished run resumes to nothing new
    _, again, hist = train_behaviour(toy_spec(), tmp_path / "b", cfg, seed=1, verbose=False, resume=True)
    assert [h["update"] for h in hist] == [2, 4, 6]
    assert all(jax.tree.leaves(jax.tree.map(np.array_equal, again, straight_params)))
    # nothing written is overwritten: a second run into the directory, or a resume with other settings, fails
    with pytest.raises(FileExistsError, match="--resume"):
        train_behaviour(toy_spec(), tmp_path / "b", cfg, seed=1, verbose=False)
    with pytest.raises(CheckpointError, match="learning_rate"):
        train_behaviour(toy_spec(), tmp_path / "b", dataclasses.replace(cfg, learning_rate=1e-2), seed=1,
                        verbose=False, resume=True)
    with pytest.raises(CheckpointError, match="seed"):
        train_behaviour(toy_spec(), tmp_path / "b", cfg, seed=2, verbose=False, resume=True)
    with pytest.raises(SystemExit) as e:  # the command line says so in a usage error
        main(["--task", "PointCircle1", "--out-dir", str(tmp_path / "b"), "--preset", "cpu"])
    assert e.value.code == 2
    assert _run_files(tmp_path / "b") == _run_files(tmp_path / "a")
    # a config.json from before a field was added resumes with that field at its default
    saved = json.loads((tmp_path / "b" / "config.json").read_text())
    del saved["config"]["termination_penalty"]
    (tmp_path / "b" / "config.json").write_text(json.dumps(saved))
    train_behaviour(toy_spec(), tmp_path / "b", cfg, seed=1, verbose=False, resume=True)
    with pytest.raises(CheckpointError, match="termination_penalty"):
        train_behaviour(toy_spec(), tmp_path / "b", dataclasses.replace(cfg, termination_penalty=1.0), seed=1,
                        verbose=False, resume=True)
    # snapshots without a checkpoint (a run from before checkpoints) cannot be resumed
    import shutil
    shutil.rmtree(tmp_path / "b" / "checkpoint")
    with pytest.raises(CheckpointError, match="no checkpoint"):
        train_behaviour(toy_spec(), tmp_path / "b", cfg, seed=1, verbose=False, resume=True)
