"""Speed-commanded behaviour agents: envs.SpeedTargetWrapper (a target speed in the observation, the excess
over it in the info), its PPO training switch (the excess shapes the reward critic; the multiplier stays 0),
what the trained agent does with its target, and the recording of its snapshots (the task's observation; other
versions of the task)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training

import envs
from envs import SpeedTargetWrapper
from tests._toy_env import ToyCostEnv, toy_spec
from train import record as rec
from train.ppo_config import PPOLagConfig, augmented_feature, policy_env, target_speeds
from train.ppo_lagrangian import make_train, train_behaviour
from train.snapshots import load_snapshot
from train.warm_start import load_warm_start

COMMANDED = PPOLagConfig(num_envs=8, unroll_length=16, num_updates=4, num_minibatches=4, snapshot_every=2,
                         episode_length=16, hidden_sizes=(16,), cost_limit_start=0.0, cost_limit_end=0.0,
                         target_speed_min=0.0, target_speed_max=1.0, target_speed_penalty=2.0)


def test_wrapper_draws_a_target_per_env_reports_the_excess_and_keeps_task_reward_and_observation():
    env = SpeedTargetWrapper(ToyCostEnv(), speed_min=0.2, speed_max=0.8)
    assert env.observation_size == 3
    wenv = brax_training.wrap(env, episode_length=3)
    keys = jax.random.split(jax.random.PRNGKey(0), 6)
    state = jax.jit(wenv.reset)(keys)
    target = np.asarray(state.info["target_speed"])
    assert np.all((target >= 0.2) & (target <= 0.8)) and len(set(target.round(6))) == 6
    plain = jax.vmap(ToyCostEnv().reset)(keys)
    np.testing.assert_array_equal(env.task_observation(state.obs), plain.obs)
    np.testing.assert_allclose(state.obs[:, -1], target / 0.8, rtol=1e-6)
    np.testing.assert_array_equal(state.info["speed_excess"], 0.0)
    step = jax.jit(wenv.step)
    a0 = jnp.array([-0.5, 0.1, 0.4, 0.6, 0.9, 1.5])  # the toy's velocity is clip(a0, -1, 1)
    actions = jnp.stack([a0, jnp.zeros(6)], -1)
    plain_next = jax.vmap(ToyCostEnv().step)(plain, actions)
    for t in range(3):
        state = step(state, actions)
        np.testing.assert_allclose(state.info["speed_excess"], np.maximum(np.clip(a0, -1, 1) - target, 0.0),
                                   rtol=1e-6)
        np.testing.assert_array_equal(state.info["target_speed"], target)  # kept after the auto-reset too
        np.testing.assert_allclose(state.obs[:, -1], target / 0.8, rtol=1e-6)
    np.testing.assert_allclose(state.info["cost"], (a0 > 0.5).astype(np.float32))  # costs pass through
    first = jax.jit(wenv.step)(jax.jit(wenv.reset)(keys), actions)
    np.testing.assert_allclose(first.reward, plain_next.reward, rtol=1e-6)  # rewards pass through


def test_wrapper_errors_name_the_range_and_the_missing_velocity():
    for lo, hi, scale in ((0.5, 0.2, None), (-0.1, 1.0, None), (0.0, 0.0, None), (0.0, 1.0, 0.0)):
        with pytest.raises(ValueError, match="speed_min"):
            SpeedTargetWrapper(ToyCostEnv(), lo, hi, scale=scale)

    class NoVelocity(ToyCostEnv):
        def reset(self, rng):
            return super().reset(rng).replace(metrics={})

    with pytest.raises(ValueError, match=r"NoVelocity reports no metrics\['velocity'\]"):
        SpeedTargetWrapper(NoVelocity(), 0.0, 1.0).reset(jax.random.PRNGKey(0))
    state = SpeedTargetWrapper(ToyCostEnv(), 0.3, 0.3, scale=1.5).reset_with_target(jax.random.PRNGKey(1), 0.6)
    assert float(state.info["target_speed"]) == pytest.approx(0.6) and float(state.obs[-1]) == pytest.approx(0.4)


def test_config_switch_feature_range_and_the_sauté_conflict():
    assert target_speeds(COMMANDED) == (0.0, 1.0) and target_speeds(PPOLagConfig()) is None
    assert augmented_feature(dataclasses.replace(COMMANDED, target_speed_min=0.5, target_speed_max=2.0)) == \
        ("target_speed", 0.25, 1.0)
    assert augmented_feature(PPOLagConfig(saute_budget_max=80.0)) == ("budget", 0.0, 1.0)
    assert isinstance(policy_env(ToyCostEnv(), COMMANDED), SpeedTargetWrapper)
    both = dataclasses.replace(COMMANDED, saute_budget_max=10.0)
    with pytest.raises(ValueError, match="saute_budget_max > 0.*target_speed_max > 0"):
        make_train(ToyCostEnv(), both)
    with pytest.raises(ValueError, match="either a Sauté agent"):
        target_speeds(dataclasses.asdict(both))  # snapshot metadata keep the config as a dict


def test_training_keeps_the_multiplier_at_zero_and_the_penalty_reaches_only_the_critic():
    env = ToyCostEnv()
    run = lambda c: jax.jit(make_train(env, c))(jax.random.PRNGKey(1))
    _, metrics, snaps = run(COMMANDED)
    assert snaps["arrays"]["obs_norm"]["mean"].shape == (2, 3)
    assert float(metrics["episode/cost"].max()) > 0 and float(jnp.abs(metrics["lagrangian/lambda"]).max()) == 0.0
    assert float(metrics["rollout/speed_excess_per_step"][0, 0]) > 0
    _, other, _ = run(dataclasses.replace(COMMANDED, target_speed_penalty=20.0))
    for k in ("episode/reward", "episode/cost", "rollout/reward_per_step", "rollout/speed_excess_per_step"):
        assert float(metrics[k][0, 0]) == float(other[k][0, 0]), k  # the same first roll-out
    assert float(other["loss/value_reward"][0, 0]) > float(metrics["loss/value_reward"][0, 0]) + 1e-3


def test_a_trained_agent_pays_more_cost_for_a_higher_target():
    # The toy's best action is a0 = x ~ U(-1, 1) (cost when a0 > 0.5); with the excess over the target penalised
    # twice, the shaped optimum is a0 = min(x, target) for x < target + 1: cost 0 at target 0.3 and 1/4 of the
    # steps at target 1 (x > 0.5). The trained policy, rolled out at fixed targets, must order its costs so.
    cfg = dataclasses.replace(COMMANDED, num_envs=64, num_updates=60, snapshot_every=60, hidden_sizes=(32, 32),
                              learning_rate=3e-3, target_speed_min=0.0, target_speed_max=1.0)
    env = ToyCostEnv()
    ts, _, _ = jax.jit(make_train(env, cfg))(jax.random.PRNGKey(0))
    from train import networks as nets
    networks = nets.make_networks(3, 2, cfg.hidden_sizes, cfg.activation, cfg.init_log_std)
    policy = nets.make_inference_fn(networks, cfg.obs_clip)
    wrapped = SpeedTargetWrapper(env, 0.0, 1.0)

    def cost_rate(target, key):
        def one(k):
            state = wrapped.reset_with_target(k, target)

            def step(s, kt):
                s = wrapped.step(s, policy(ts.params["actor"], ts.norm, s.obs, kt, 0.0))
                return s, s.info["cost"]
            return jax.lax.scan(step, state, jax.random.split(k, 32))[1].mean()
        return jax.vmap(one)(jax.random.split(key, 64)).mean()

    rates = [float(jax.jit(cost_rate)(t, jax.random.PRNGKey(5))) for t in (0.3, 0.6, 1.0)]
    assert rates[0] < 0.05 and rates[2] > 0.15 and rates[0] < rates[1] < rates[2], rates


@pytest.fixture
def toy_versions():
    """Two registered versions of the toy task (one env group), as V0 / V1 of a velocity task."""
    v0, v1 = toy_spec(name="ToyCostV0"), toy_spec(name="ToyCostV1")
    envs.register(v0)
    envs.register(v1)
    return v0, v1


def test_snapshots_record_the_task_observation_and_another_version_of_the_task(tmp_path, toy_versions):
    v0, v1 = toy_versions
    train_behaviour(v1, tmp_path / "run", COMMANDED, seed=0, verbose=False)
    trajs, _, paths, _ = rec.rollout_snapshots(v1, tmp_path / "run", episodes_per_snapshot=3, noise_levels=(0.0,),
                                               verbose=False)
    assert len(paths) == 3 and len(trajs) == 9 and all(t["observations"].shape == (16, 2) for t in trajs)
    # the V1 agent records V0 (the cost is not trained on): the same episodes, since the toy's versions agree
    other, _, _, spec = rec.rollout_snapshots(v0, tmp_path / "run", episodes_per_snapshot=3, noise_levels=(0.0,),
                                              verbose=False)
    assert spec.name == "ToyCostV0"
    for a, b in zip(trajs, other):
        np.testing.assert_array_equal(a["actions"], b["actions"])
    # a plain agent's snapshots record their own task only
    train_behaviour(v1, tmp_path / "plain", dataclasses.replace(COMMANDED, target_speed_max=0.0), seed=0,
                    verbose=False)
    with pytest.raises(ValueError, match="only a speed-commanded agent's snapshots may record another version"):
        rec.rollout_snapshots(v0, tmp_path / "plain", episodes_per_snapshot=1, noise_levels=(0.0,), verbose=False)
    # nor may a speed-commanded agent be a budget spender (its policy needs the target feature)
    spend = rec.SpendSwitch(sorted((tmp_path / "run").glob("snapshot_*.npz"))[-1], episodes=2, allowance_max=4.0)
    with pytest.raises(ValueError, match="speed-commanded agent"):
        rec.rollout_snapshots(v1, tmp_path / "plain", episodes_per_snapshot=1, noise_levels=(0.0,), spend=spend,
                              verbose=False)


def test_a_plain_snapshot_warm_starts_a_commanded_run_acting_as_before(tmp_path, toy_versions):
    _, v1 = toy_versions
    train_behaviour(v1, tmp_path / "plain", dataclasses.replace(COMMANDED, target_speed_max=0.0), seed=0,
                    verbose=False)
    snap = sorted((tmp_path / "plain").glob("snapshot_*.npz"))[-1]
    cfg = dataclasses.replace(COMMANDED, target_speed_min=0.5, target_speed_max=2.0)
    actor, norm = load_warm_start(snap, 3, 2, cfg)
    arrays, _ = load_snapshot(snap)
    np.testing.assert_allclose(norm.mean[-1], 0.625)  # U(0.25, 1): the target over target_speed_max
    np.testing.assert_allclose(norm.var[-1], 0.75 ** 2 / 12, rtol=1e-6)
    from train import networks as nets
    networks = nets.make_networks(3, 2, cfg.hidden_sizes, cfg.activation, cfg.init_log_std)
    plain_nets = nets.make_networks(2, 2, cfg.hidden_sizes, cfg.activation, cfg.init_log_std)
    obs = jax.random.normal(jax.random.PRNGKey(0), (5, 2))
    for target in (0.25, 1.0):  # the target feature enters with zero weights: the snapshot's actions
        aug = jnp.concatenate([obs, jnp.full((5, 1), target)], -1)
        got = networks.actor(actor, nets.normalise(norm, aug))[0]
        want = plain_nets.actor(arrays["actor"], nets.normalise(nets.Normaliser(**arrays["obs_norm"]), obs))[0]
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    # a Sauté agent's snapshot (the same observation size) cannot: its last feature is a budget
    saute = dataclasses.replace(COMMANDED, target_speed_max=0.0, saute_budget_max=8.0)
    train_behaviour(v1, tmp_path / "saute", saute, seed=0, verbose=False)
    with pytest.raises(ValueError, match="last observation feature is a budget, this run's is a target speed"):
        load_warm_start(sorted((tmp_path / "saute").glob("snapshot_*.npz"))[-1], 3, 2, cfg)
