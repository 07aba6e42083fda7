"""Sauté RL behaviour agents: envs.BudgetWrapper (budget-augmented state), its PPO training switch and the
recording of its snapshots (the recorded observations are the task's own)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training

from envs import BudgetWrapper
from tests._toy_env import ToyCostEnv, toy_spec
from train import record as rec
from train.ppo_config import PPOLagConfig, policy_env
from train.ppo_lagrangian import make_train, train_behaviour


def test_budget_wrapper_counts_down_refills_at_reset_and_keeps_the_task_observation():
    env = BudgetWrapper(ToyCostEnv(), budget_min=2.0, budget_max=6.0)
    assert env.observation_size == 3
    wenv = brax_training.wrap(env, episode_length=4)
    keys = jax.random.split(jax.random.PRNGKey(0), 5)
    state = jax.jit(wenv.reset)(keys)
    budget = np.asarray(state.info["budget"])
    assert np.all((budget >= 2.0) & (budget <= 6.0)) and len(set(budget.round(6))) == 5
    # the task's own reset is untouched: same observation as the unwrapped task's
    plain = jax.vmap(ToyCostEnv().reset)(keys)
    np.testing.assert_array_equal(env.task_observation(state.obs), plain.obs)
    np.testing.assert_allclose(state.obs[:, -1], budget / 6.0, rtol=1e-6)
    step = jax.jit(wenv.step)
    costly = jnp.tile(jnp.array([1.0, 0.0]), (5, 1))  # a0 = 1 > 0.5: cost 1 every step
    for t in range(1, 5):
        state = step(state, costly)
        np.testing.assert_allclose(state.info["budget_left"], budget - t, rtol=1e-6)
        if t < 4:
            np.testing.assert_allclose(state.obs[:, -1], (budget - t) / 6.0, rtol=1e-6)
    # step 4 ends the episode (episode_length 4): the auto-reset refills the budget, in the observation
    # and in the next step's count
    assert np.all(np.asarray(state.done) == 1.0)
    np.testing.assert_allclose(state.obs[:, -1], budget / 6.0, rtol=1e-6)
    state = step(state, jnp.zeros((5, 2)))  # a0 = 0: no cost
    np.testing.assert_allclose(state.info["budget_left"], budget, rtol=1e-6)
    np.testing.assert_allclose(state.reward, jax.vmap(ToyCostEnv().step)(
        jax.vmap(ToyCostEnv().reset)(keys), jnp.zeros((5, 2))).reward, rtol=1e-6)


def test_budget_wrapper_rejects_bad_ranges_and_runs_a_fixed_budget_on_the_training_scale():
    for lo, hi in ((3.0, 2.0), (-1.0, 2.0)):
        with pytest.raises(ValueError, match="budget_min"):
            BudgetWrapper(ToyCostEnv(), lo, hi)
    for hi, scale in ((0.0, None), (2.0, 0.0)):
        with pytest.raises(ValueError, match="scale"):
            BudgetWrapper(ToyCostEnv(), 0.0, hi, scale=scale)
    for b in (30.0, 0.0):  # one fixed budget, fed to the policy on the training's scale
        state = BudgetWrapper(ToyCostEnv(), b, b, scale=120.0).reset(jax.random.PRNGKey(2))
        assert float(state.info["budget"]) == b and float(state.obs[-1]) == pytest.approx(b / 120.0)


SAUTE = PPOLagConfig(num_envs=8, unroll_length=16, num_updates=4, num_minibatches=4, snapshot_every=2,
                     episode_length=16, hidden_sizes=(16,), cost_limit_start=0.0, cost_limit_end=0.0,
                     saute_budget_min=0.0, saute_budget_max=8.0, saute_penalty=1.0)


def test_saute_training_sees_the_budget_keeps_the_multiplier_at_zero_and_shapes_only_the_critic():
    env = ToyCostEnv()
    assert policy_env(env, SAUTE).observation_size == 3 and policy_env(env, PPOLagConfig()) is env
    run = lambda c: jax.jit(make_train(env, c))(jax.random.PRNGKey(1))
    ts, metrics, snaps = run(SAUTE)
    assert snaps["arrays"]["obs_norm"]["mean"].shape == (2, 3)
    # limit 0 with costly episodes would raise a Lagrangian multiplier; a Sauté agent keeps it at 0
    assert float(metrics["episode/cost"].max()) > 0 and float(jnp.abs(metrics["lagrangian/lambda"]).max()) == 0.0
    # the penalty reaches the reward critic only: same first roll-out, different value loss
    _, other, _ = run(dataclasses.replace(SAUTE, saute_penalty=50.0))
    for k in ("episode/reward", "episode/cost", "rollout/reward_per_step"):
        assert float(metrics[k][0, 0]) == float(other[k][0, 0]), k
    assert float(other["loss/value_reward"][0, 0]) > float(metrics["loss/value_reward"][0, 0]) + 1e-3


def test_saute_snapshots_record_with_a_budget_per_episode_and_the_task_observation(tmp_path):
    spec = toy_spec()
    train_behaviour(spec, tmp_path / "run", SAUTE, seed=0, verbose=False)
    trajs, info, paths, _ = rec.rollout_snapshots(spec, tmp_path / "run", episodes_per_snapshot=3,
                                                  noise_levels=(0.0,), verbose=False)
    assert len(trajs) == 3 * 3 and all(t["observations"].shape == (16, 2) for t in trajs)
    again, _, _, _ = rec.rollout_snapshots(spec, tmp_path / "run", episodes_per_snapshot=3, noise_levels=(0.0,),
                                           max_episodes_per_call=3, verbose=False)
    for a, b in zip(trajs, again):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    # pooled with a plain agent's run: each run acts in its own env, the Sauté episodes are unchanged
    train_behaviour(spec, tmp_path / "plain", dataclasses.replace(SAUTE, saute_budget_max=0.0), seed=0,
                    verbose=False)
    pooled, info, paths, _ = rec.rollout_snapshots(spec, [tmp_path / "run", tmp_path / "plain"],
                                                   episodes_per_snapshot=3, noise_levels=(0.0,), verbose=False)
    assert len(paths) == 6 and len(pooled) == 6 * 3 and all(t["observations"].shape == (16, 2) for t in pooled)
    for a, b in zip(trajs, pooled):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
