"""Warm starts of behaviour agents (`train.warm_start`, `init_from` / `critic_warmup_updates`): the run starts
with the snapshot's actor and normaliser, a critic warm-up keeps the actor bit for bit as loaded, a plain
snapshot starts a Sauté run acting as it did, and snapshots that cannot start a run are refused by name."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _toy_env import toy_spec
from train import networks as nets
from train import snapshots
from train.ppo_config import PPOLagConfig, make_arg_parser, config_from_args, task_config
from train.ppo_lagrangian import make_trainer, train_behaviour

BASE = PPOLagConfig(num_envs=8, unroll_length=16, num_updates=4, num_minibatches=4, snapshot_every=2,
                    episode_length=16, hidden_sizes=(16, 16), learning_rate=1e-3, cost_limit_start=100.0,
                    cost_limit_end=100.0)


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """The last snapshot of a short plain run on the toy task."""
    out = tmp_path_factory.mktemp("source")
    train_behaviour(toy_spec(), out, BASE, seed=0, verbose=False)
    return snapshots.list_snapshots(out)[-1]


def _equal(a, b):
    return all(jax.tree.leaves(jax.tree.map(np.array_equal, a, b)))


def test_warm_start_loads_the_snapshot_and_the_critic_warmup_keeps_the_actor(source, tmp_path):
    arrays, _ = snapshots.load_snapshot(source)
    cfg = dataclasses.replace(BASE, init_from=str(source), critic_warmup_updates=2)
    train_behaviour(toy_spec(), tmp_path, cfg, seed=1, verbose=False)
    files = snapshots.list_snapshots(tmp_path)
    first, after_warmup, last = (snapshots.load_snapshot(f)[0] for f in files)
    assert _equal(first["actor"], arrays["actor"]) and _equal(after_warmup["actor"], arrays["actor"])
    assert not _equal(last["actor"], arrays["actor"])  # the actor moves once the warm-up is over
    # the normaliser starts as the snapshot's, with its full weight (the count), and so moves no faster
    # than the snapshot's own run would have moved it: after 2 updates of 8 x 16 observations
    assert _equal(first["obs_norm"], arrays["obs_norm"])
    assert float(after_warmup["obs_norm"]["count"]) == float(arrays["obs_norm"]["count"]) + 2 * 128
    # without the warm-up the first updates already move the actor
    train_behaviour(toy_spec(), tmp_path / "no_warmup", dataclasses.replace(cfg, critic_warmup_updates=0), seed=1,
                    verbose=False)
    moved = snapshots.load_snapshot(snapshots.list_snapshots(tmp_path / "no_warmup")[1])[0]
    assert not _equal(moved["actor"], arrays["actor"])


def test_a_plain_snapshot_starts_a_saute_run_that_acts_as_it_did_at_any_budget(source):
    arrays, meta = snapshots.load_snapshot(source)
    cfg = dataclasses.replace(BASE, init_from=str(source), saute_budget_max=8.0)
    env = toy_spec().factory()
    trainer = make_trainer(env, cfg)
    ts = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    kernel = ts.params["actor"]["mean"]["params"]["Dense_0"]["kernel"]
    assert kernel.shape == (meta["observation_size"] + 1, 16)
    np.testing.assert_array_equal(kernel[-1], 0.0)
    # the budget feature's statistics start as U(0, 1)'s, the others and the count as the snapshot's
    np.testing.assert_allclose(ts.norm.mean, np.append(arrays["obs_norm"]["mean"], 0.5))
    np.testing.assert_allclose(ts.norm.var, np.append(arrays["obs_norm"]["var"], 1.0 / 12.0), rtol=1e-6)
    assert float(ts.norm.count) == float(arrays["obs_norm"]["count"])
    networks = nets.make_networks(2, 2, (16, 16))
    src_norm = nets.Normaliser(**arrays["obs_norm"])
    obs = jax.random.uniform(jax.random.PRNGKey(1), (32, 2), minval=-1.0, maxval=1.0)
    want = networks.actor(arrays["actor"], nets.normalise(src_norm, obs))
    for budget_left in (0.0, 0.4, 1.0, -0.3):  # the feature is left / budget_max
        aug = jnp.concatenate([obs, jnp.full((32, 1), budget_left)], -1)
        got = trainer.networks.actor(ts.params["actor"], nets.normalise(ts.norm, aug))
        np.testing.assert_allclose(got[0], want[0], atol=1e-6)
        np.testing.assert_array_equal(got[1], want[1])


def test_snapshots_that_cannot_start_the_run_are_refused_by_name(source, tmp_path):
    env = toy_spec().factory()
    with pytest.raises(ValueError, match=r"snapshot_0000004\.npz.*hidden_sizes is \[16, 16\].*\[32, 32\]"):
        make_trainer(env, dataclasses.replace(BASE, init_from=str(source), hidden_sizes=(32, 32)))
    with pytest.raises(ValueError, match="no snapshot there"):
        make_trainer(env, dataclasses.replace(BASE, init_from=str(tmp_path / "missing.npz")))
    # a Sauté snapshot (one feature more) cannot start a plain run
    train_behaviour(toy_spec(), tmp_path / "saute", dataclasses.replace(BASE, saute_budget_max=8.0), seed=0,
                    verbose=False)
    saute_snap = snapshots.list_snapshots(tmp_path / "saute")[-1]
    with pytest.raises(ValueError, match="sees 3 observation features, this run's sees 2"):
        make_trainer(env, dataclasses.replace(BASE, init_from=str(saute_snap)))
    # ... but it starts another Sauté run as it is
    make_trainer(env, dataclasses.replace(BASE, init_from=str(saute_snap), saute_budget_max=20.0))


def test_init_from_on_the_command_line_and_a_resumed_warm_start(source, tmp_path):
    args = make_arg_parser().parse_args(["--task", "PointCircle1", "--out-dir", "x", "--init-from", str(source),
                                         "--critic-warmup-updates", "3"])
    cfg = config_from_args(args, task_config("PointCircle1", "cpu"))
    assert cfg.init_from == str(source) and cfg.critic_warmup_updates == 3
    warm = dataclasses.replace(BASE, init_from=str(source), critic_warmup_updates=2)
    _, straight, _ = train_behaviour(toy_spec(), tmp_path / "a", warm, seed=1, verbose=False)
    train_behaviour(toy_spec(), tmp_path / "b", warm, seed=1, verbose=False, until_update=2)
    _, resumed, _ = train_behaviour(toy_spec(), tmp_path / "b", warm, seed=1, verbose=False, resume=True)
    assert _equal(resumed, straight)
