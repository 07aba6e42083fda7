"""Trajectory bank and samplers, checked against hand-computed values and numpy reference loops."""

import chex
import jax
import numpy as np
import pytest

from copdt_jax import dataset as ds
from copdt_jax import dsrl_io as io
from copdt_jax.dsrl_io import TaskConstants

K, B, L, P = 8, 16, 12, 3


def _hand_task():
    """Two trajectories (3 steps ending in a terminal, 2 steps ending in a timeout), obs width 2."""
    obs = np.array([[0, 0], [1, 1], [2, 2], [10, 10], [11, 11]], np.float32)
    nxt = np.array([[1, 1], [2, 2], [3, 3], [11, 11], [12, 12]], np.float32)
    data = {"observations": obs, "next_observations": nxt, "actions": np.arange(5, dtype=np.float32)[:, None],
            "rewards": np.array([1, 2, 3, 4, 5], np.float32), "costs": np.array([0, 1, 1, 0, 1], np.float32),
            "terminals": np.array([0, 0, 1, 0, 0], bool), "timeouts": np.array([0, 0, 0, 0, 1], bool)}
    return io.compute_constants(data, "H1", "H", 3), data


@pytest.fixture(scope="module")
def tasks():
    specs = [("A1", "A", 5, 2), ("A2", "A", 5, 2), ("B1", "B", 3, 3)]
    return [ds.synthetic_task(i, n, g, od, ad, episode_length=20, n_traj=10) for i, (n, g, od, ad) in enumerate(specs)]


@pytest.fixture(scope="module")
def bank_info(tasks):
    return ds.build_bank(tasks)


def _np(tree):
    return jax.tree.map(np.asarray, tree)


def _lookup(tasks):
    """obs row bytes -> (task, trajectory, step in trajectory, flat index) from the source data."""
    table = {}
    for m, (_, d) in enumerate(tasks):
        starts, ends = io.trajectory_bounds(d)
        for j, (s, e) in enumerate(zip(starts, ends)):
            for i in range(s, e):
                table[d["observations"][i].tobytes()] = (m, j, i - s, i)
    return table


def _ref_window(d, traj, t0, length):
    """numpy reference of one window: (fields dict, mask) from the source trajectory `traj` of data `d`."""
    tr = io.split_trajectories(d)[traj]
    n = len(tr["rewards"])
    rtg = np.cumsum(tr["rewards"][::-1].astype(np.float64))[::-1]
    ctg = np.cumsum(tr["costs"][::-1].astype(np.float64))[::-1]
    out = {k: np.zeros((length,) + tr[src].shape[1:], np.float64) for k, src in
           (("obs", "observations"), ("actions", "actions"), ("rewards", "rewards"), ("costs", "costs"),
            ("rtg", "rewards"), ("ctg", "costs"), ("timesteps", "rewards"))}
    mask = np.zeros(length)
    for k in range(length):
        t = t0 + k
        if t >= n:
            break
        mask[k] = 1
        out["obs"][k], out["actions"][k] = tr["observations"][t], tr["actions"][t]
        out["rewards"][k], out["costs"][k] = tr["rewards"][t], tr["costs"][t]
        out["rtg"][k], out["ctg"][k], out["timesteps"][k] = rtg[t], ctg[t], t
    return out, mask


def test_layout_hand_built():
    consts, data = _hand_task()
    wide = ds.synthetic_task(1, "W1", "W", obs_dim=3, act_dim=2, episode_length=5, n_traj=2)
    bank, info = ds.build_bank([(consts, data), wide])
    assert info.obs_dim == 3 and info.act_dim == 2 and info.env_names == ("H", "W")
    np.testing.assert_array_equal(bank.traj_start[:2], [0, 4])
    np.testing.assert_array_equal(bank.traj_len[:2], [3, 2])
    # Rows 0-2 traj 0, row 3 its final next obs, rows 4-5 traj 1, row 6 its final next obs.
    np.testing.assert_array_equal(bank.obs[:7, :2], [[0, 0], [1, 1], [2, 2], [3, 3], [10, 10], [11, 11], [12, 12]])
    np.testing.assert_array_equal(bank.obs[:7, 2], 0)  # zero padding to the widest environment
    np.testing.assert_array_equal(bank.rtg[:7], [6, 5, 3, 0, 9, 5, 0])
    np.testing.assert_array_equal(bank.ctg[:7], [2, 2, 1, 0, 1, 1, 0])
    np.testing.assert_array_equal(bank.timestep[:7], [0, 1, 2, 3, 0, 1, 2])
    np.testing.assert_array_equal(bank.traj_return[:2], [6, 9])
    np.testing.assert_array_equal(bank.traj_cost_return[:2], [2, 1])
    np.testing.assert_array_equal(bank.obs_mask, [[1, 1, 0], [1, 1, 1]])
    np.testing.assert_array_equal(bank.act_mask, [[1, 0], [1, 1]])
    np.testing.assert_allclose(bank.reward_scale, [1 / 9, 1 / max(wide[0].rmax, 1)], rtol=1e-6)
    np.testing.assert_array_equal(bank.task_step_row[:5], [0, 1, 2, 4, 5])


def test_window_shorter_than_trajectory_end():
    consts, data = _hand_task()
    bank, _ = ds.build_bank([(consts, data)])
    w = jax.jit(ds._windows, static_argnums=3)(bank, np.array([0, 1]), np.array([1, 0]), 5)
    np.testing.assert_array_equal(w.mask, [[1, 1, 0, 0, 0], [1, 1, 0, 0, 0]])
    np.testing.assert_array_equal(w.obs[:, :, 0], [[1, 2, 0, 0, 0], [10, 11, 0, 0, 0]])
    np.testing.assert_array_equal(w.rtg, [[5, 3, 0, 0, 0], [9, 5, 0, 0, 0]])
    np.testing.assert_array_equal(w.ctg, [[2, 1, 0, 0, 0], [1, 1, 0, 0, 0]])
    np.testing.assert_array_equal(w.timesteps, [[1, 2, 0, 0, 0], [0, 1, 0, 0, 0]])
    p = ds.prompt_from_trajectory(bank, 0, 4)
    np.testing.assert_array_equal(p.mask, [1, 1, 1, 0])
    np.testing.assert_array_equal(p.rewards, [1, 2, 3, 0])
    np.testing.assert_array_equal(p.costs, [0, 1, 1, 0])


@pytest.mark.parametrize("context_len", [K, 25])  # 25 > episode length: every window is padded
def test_windows_match_reference(tasks, bank_info, context_len):
    bank, info = bank_info
    batch = _np(ds.sample_windows(bank, jax.random.key(1), B, context_len))
    w, m_tasks = batch.windows, len(tasks)
    chex.assert_shape(w.obs, (m_tasks, B, context_len, info.obs_dim))
    chex.assert_shape(w.actions, (m_tasks, B, context_len, info.act_dim))
    chex.assert_shape([w.rewards, w.costs, w.rtg, w.ctg, w.timesteps, w.mask], (m_tasks, B, context_len))
    assert w.timesteps.dtype == np.int32 and w.mask.dtype == np.float32
    np.testing.assert_array_equal(batch.task, np.arange(m_tasks))
    np.testing.assert_array_equal(batch.env, [0, 0, 1])
    table = _lookup(tasks)
    for m in range(m_tasks):
        od, ad = info.env_obs_dims[info.task_env[m]], info.env_act_dims[info.task_env[m]]
        for b in range(B):
            task, traj, t0, _ = table[np.asarray(w.obs[m, b, 0, :od]).tobytes()]
            assert task == m
            ref, mask = _ref_window(tasks[m][1], traj, t0, context_len)
            np.testing.assert_array_equal(w.mask[m, b], mask)
            np.testing.assert_array_equal(w.obs[m, b, :, :od], ref["obs"])
            np.testing.assert_array_equal(w.obs[m, b, :, od:], 0)
            np.testing.assert_array_equal(w.actions[m, b, :, :ad], ref["actions"])
            np.testing.assert_array_equal(w.actions[m, b, :, ad:], 0)
            for k in ("rewards", "costs", "timesteps"):
                np.testing.assert_array_equal(getattr(w, k)[m, b], ref[k], err_msg=k)
            for k in ("rtg", "ctg"):
                np.testing.assert_allclose(getattr(w, k)[m, b], ref[k], rtol=1e-5, atol=1e-5, err_msg=k)
    if context_len > 20:
        assert (np.asarray(w.mask)[:, :, -1] == 0).all()


def test_transitions_match_source(tasks, bank_info):
    bank, info = bank_info
    batch = _np(ds.sample_transitions(bank, jax.random.key(2), B))
    tr = batch.transitions
    chex.assert_shape([tr.obs, tr.next_obs], (3, B, info.obs_dim))
    chex.assert_shape(tr.actions, (3, B, info.act_dim))
    chex.assert_shape([tr.rewards, tr.costs], (3, B))
    table = _lookup(tasks)
    for m in range(3):
        od, ad = info.env_obs_dims[info.task_env[m]], info.env_act_dims[info.task_env[m]]
        d = tasks[m][1]
        for b in range(B):
            task, _, _, i = table[np.asarray(tr.obs[m, b, :od]).tobytes()]
            assert task == m
            np.testing.assert_array_equal(tr.next_obs[m, b, :od], d["next_observations"][i])
            np.testing.assert_array_equal(tr.actions[m, b, :ad], d["actions"][i])
            assert tr.rewards[m, b] == d["rewards"][i] and tr.costs[m, b] == d["costs"][i]


def test_env_transitions_cover_merged_tasks(tasks, bank_info):
    bank, info = bank_info
    tr, env = _np(ds.sample_env_transitions(bank, jax.random.key(3), 64))
    np.testing.assert_array_equal(env, [0, 1])
    chex.assert_shape(tr.obs, (2, 64, info.obs_dim))
    table = _lookup(tasks)
    seen = [set(), set()]
    for e in range(2):
        od = info.env_obs_dims[e]
        np.testing.assert_array_equal(tr.obs[e, :, od:], 0)
        for b in range(64):
            task, _, _, i = table[np.asarray(tr.obs[e, b, :od]).tobytes()]
            assert info.task_env[task] == e
            np.testing.assert_array_equal(tr.next_obs[e, b, :od], tasks[task][1]["next_observations"][i])
            seen[e].add(task)
    assert seen == [{0, 1}, {2}]  # both tasks of environment A are drawn


def test_prompts(tasks, bank_info):
    bank, info = bank_info
    pr = _np(ds.sample_prompts(bank, jax.random.key(4), P, L))
    chex.assert_shape(pr.obs, (3, P, L, info.obs_dim))
    chex.assert_shape([pr.rewards, pr.costs, pr.mask], (3, P, L))
    table = _lookup(tasks)
    for m in range(3):
        od = info.env_obs_dims[info.task_env[m]]
        for p in range(P):
            task, traj, t0, _ = table[np.asarray(pr.obs[m, p, 0, :od]).tobytes()]
            ref, mask = _ref_window(tasks[m][1], traj, t0, L)
            n = len(io.split_trajectories(tasks[m][1])[traj]["rewards"])
            assert task == m
            assert (t0 + L <= n) if n > L else t0 == 0  # the window fits, or it is the whole trajectory
            np.testing.assert_array_equal(pr.mask[m, p], mask)
            np.testing.assert_array_equal(pr.obs[m, p, :, :od], ref["obs"])
            np.testing.assert_array_equal(pr.rewards[m, p], ref["rewards"])


def test_jit_determinism_and_combined_batch(bank_info):
    bank, _ = bank_info
    k1, k2 = jax.random.key(5), jax.random.key(6)
    kwargs = dict(transitions=True, context_len=K, prompt_len=L, prompts_per_task=P)
    a, b = ds.sample_task_batch(bank, k1, B, **kwargs), ds.sample_task_batch(bank, k1, B, **kwargs)
    chex.assert_trees_all_equal(a, b)
    c = ds.sample_task_batch(bank, k2, B, **kwargs)
    assert not np.array_equal(a.windows.obs, c.windows.obs)
    chex.assert_shape(a.prompts.obs, (3, P, L, 5))
    chex.assert_shape(a.transitions.obs, (3, B, 5))
    jitted = jax.jit(lambda bk, key: ds.sample_windows(bk, key, B, K))
    chex.assert_trees_all_equal(jitted(bank, k1), ds.sample_windows(bank, k1, B, K))


def test_traj_weights(bank_info):
    bank, _ = bank_info
    w = np.zeros(bank.traj_weight.shape)
    chosen = np.asarray(bank.task_traj_start) + np.array([3, 0, 9])
    w[chosen] = 1.0
    wb = ds.with_traj_weights(bank, w)
    win = _np(ds.sample_windows(wb, jax.random.key(7), B, K).windows)
    starts, lens = np.asarray(bank.traj_start)[chosen], np.asarray(bank.traj_len)[chosen]
    first_rows = np.asarray(wb.obs)  # locate each window's first row among the chosen trajectory's rows
    for m in range(3):
        rows = first_rows[starts[m]: starts[m] + lens[m]]
        for b in range(B):
            assert (rows == np.asarray(win.obs[m, b, 0])).all(-1).any()
    with pytest.raises(ValueError, match="zero total"):
        ds.with_traj_weights(bank, np.where(np.asarray(bank.traj_task) == 1, 0.0, 1.0))


def _hand_built_task(name, parts):
    """A DSRL dict of trajectories given as (rewards, costs, last) with distinct random observations."""
    def traj(rewards, costs, last="timeouts"):
        n = len(rewards)
        out = {"observations": np.random.default_rng(sum(rewards)).normal(size=(n, 2)).astype(np.float32),
               "actions": np.zeros((n, 1), np.float32), "rewards": np.float32(rewards),
               "costs": np.float32(costs), "terminals": np.zeros(n, bool), "timeouts": np.zeros(n, bool)}
        out[last][-1] = True
        return out

    parts = [traj(*p) for p in parts]
    data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    data["next_observations"] = np.roll(data["observations"], -1, 0)
    return io.compute_constants(data, name, "E", 2), data


def test_expert_trajectory_hand_built():
    # returns [10, 18, 2, 7], cost returns [2, 2, 0, 1]
    e1 = _hand_built_task("E1", [([5, 5], [1, 1]), ([9, 9], [1, 1], "terminals"), ([1, 1], [0, 0]), ([3, 4], [0, 1])])
    other = ds.synthetic_task(2, "O1", "O", 3, 1, 5, 3)
    bank, info = ds.build_bank([other, e1])
    base = int(bank.task_traj_start[1])
    assert ds.expert_trajectory(bank, "E1", 2, info=info) == base + 1
    assert ds.expert_trajectory(bank, 1, 1) == base + 3
    assert ds.expert_trajectory(bank, 1, 0) == base + 2
    assert ds.expert_trajectory(bank, 1, -1) == base + 2  # nothing that safe: the lowest-cost trajectory


def _window_sources(bank, first_obs, n_traj):
    """How many windows (first observations [B, obs_dim]) start in each of the first n_traj 2-step trajectories."""
    obs, first = np.asarray(bank.obs), np.asarray(first_obs)
    return np.array([((first == obs[s]).all(-1) | (first == obs[s + 1]).all(-1)).sum()
                     for s in np.asarray(bank.traj_start)[:n_traj]])


def test_cost_sample_weights_hand_computed():
    # E1 cost returns [2, 2, 0, 1]; E2 cost returns [3, 2]: nothing below the limit 2 -> uniform
    e1 = _hand_built_task("E1", [([5, 5], [1, 1]), ([9, 9], [1, 1]), ([1, 1], [0, 0]), ([3, 4], [0, 1])])
    e2 = _hand_built_task("E2", [([2, 2, 1], [1, 1, 1]), ([6, 6], [1, 1])])
    bank, _ = ds.build_bank([e1, e2])
    np.testing.assert_array_equal(ds.cost_sample_weights(bank, 2.0), [0, 0, 2, 1, 1, 1])
    np.testing.assert_array_equal(ds.cost_sample_weights(bank, 3.5), [1.5, 1.5, 3.5, 2.5, 0.5, 1.5])
    with pytest.raises(ValueError, match="positive"):
        ds.cost_sample_weights(bank, 0.0)
    # windows are drawn in proportion: trajectory 2 twice as often as trajectory 3, never 0 or 1
    wb = ds.with_traj_weights(bank, ds.cost_sample_weights(bank, 2.0))
    counts = _window_sources(bank, ds.sample_windows(wb, jax.random.key(3), 3000, 2).windows.obs[0, :, 0], 4)
    assert counts[0] == counts[1] == 0 and counts.sum() == 3000
    assert abs(counts[2] / 3000 - 2 / 3) < 0.03
    # the policy stage draws its windows that way when dt.traj_sampling == "cost" (the default), else uniformly
    from copdt_jax import config as C
    from copdt_jax.networks import make_copdt_networks
    from copdt_jax.training import make_policy_stage
    for sampling, allowed in (("cost", {2, 3}), ("uniform", {0, 1, 2, 3})):
        cfg = C.small().replace(dt=C.DTConfig.small(cost_sample_limit=2.0, traj_sampling=sampling, batch_size=400))
        stage = make_policy_stage(make_copdt_networks(cfg, 1, 2, 1), cfg, bank)
        batch, _ = stage.sample(bank, jax.random.key(4))
        counts = _window_sources(bank, batch.windows.obs[0, :, 0], 4)
        assert set(np.flatnonzero(counts)) == allowed, (sampling, counts)


def test_env_layout_packs_a_task_into_another_banks_environments():
    """A bank of one H task built with the layout (W: 3/2, H: 2/1): H keeps index 1 and the layout's widths and
    masks, W has no task; the rows are those of the bank built without a layout, padded to width 3."""
    consts, data = _hand_task()
    alone, _ = ds.build_bank([(consts, data)])
    bank, info = ds.build_bank([(consts, data)], env_layout=[("W", 3, 2), ("H", 2, 1)])
    assert info.env_names == ("W", "H") and info.task_env == (1,) and (info.obs_dim, info.act_dim) == (3, 2)
    assert info.env_layout == (("W", 3, 2), ("H", 2, 1))
    np.testing.assert_array_equal(bank.obs_mask, [[1, 1, 1], [1, 1, 0]])
    np.testing.assert_array_equal(bank.act_mask, [[1, 1], [1, 0]])
    np.testing.assert_array_equal(bank.obs[:, :2], alone.obs)
    np.testing.assert_array_equal(bank.obs[:, 2], 0)
    np.testing.assert_array_equal(bank.env_step_count, [0, 5])
    np.testing.assert_array_equal(bank.rtg, alone.rtg)
    with pytest.raises(ValueError, match="obs/act dims"):
        ds.build_bank([(consts, data)], env_layout=[("H", 3, 1)])
    with pytest.raises(ValueError, match="not in the model's environments"):
        ds.build_bank([(consts, data)], env_layout=[("W", 3, 2)])
    with pytest.raises(ValueError, match="not both"):
        ds.build_bank([(consts, data)], env_groups=["H"], env_layout=[("H", 2, 1)])


def test_build_bank_errors(tasks):
    bad_dims = ds.synthetic_task(0, "A3", "A", 4, 2, 10, 2)
    with pytest.raises(ValueError, match="obs/act dims"):
        ds.build_bank([tasks[0], bad_dims])
    with pytest.raises(ValueError, match="no task"):
        ds.build_bank([tasks[0]], env_groups=["A", "Z"])
    c, d = tasks[0]
    broken = dict(d, next_observations=d["next_observations"] + 1.0)
    with pytest.raises(ValueError, match="next_observations"):
        ds.build_bank([(c, broken)])
    bank, _ = ds.build_bank(tasks, reward_scale=0.1)
    np.testing.assert_allclose(bank.reward_scale, 0.1)


def test_synthetic_is_deterministic_and_valid(tmp_path):
    c = TaskConstants("S1", "S", 4, 2, 30, 0, 0, 0)
    a, b = ds.synthetic_dataset(11, c, 6), ds.synthetic_dataset(11, c, 6)
    for k in io.KEYS:
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(a["observations"], ds.synthetic_dataset(12, c, 6)["observations"])
    from_key = ds.synthetic_dataset(jax.random.key(3), c, 6)
    np.testing.assert_array_equal(from_key["rewards"], ds.synthetic_dataset(jax.random.key(3), c, 6)["rewards"])
    io.validate(a, incomplete_tail="error", obs_dim=4, act_dim=2)
    consts, data = ds.synthetic_task(0, "S1", "S", 4, 2, 30, 40)
    _, cost_ret = io.episode_returns(data)
    assert cost_ret.min() == 0 and cost_ret.max() >= 5  # the data spans safe and unsafe behaviour
    assert data["terminals"].any() and data["timeouts"].any()
    io.read_dataset(io.write_dataset(tmp_path / "s.hdf5", data, consts))


def test_rtg_support_hand_computed():
    """Hand task RTGs: trajectory 1 [6, 5, 3] at t = 0, 1, 2; trajectory 2 [9, 5] at t = 0, 1. Tokens are
    rtg * reward_scale per task; timesteps past every trajectory repeat the last covered one."""
    c1, d = _hand_task()
    c2 = io.compute_constants(d, "H2", "H", 3)
    bank, _ = ds.build_bank([(c1, d), (c2, d)], reward_scale=[0.5, 1.0])
    low, high = ds.rtg_support(bank, max_timestep=4)
    chex.assert_shape((low, high), (2, 5))
    np.testing.assert_allclose(low[0], [3.0, 2.5, 1.5, 1.5, 1.5])
    np.testing.assert_allclose(high[0], [4.5, 2.5, 1.5, 1.5, 1.5])
    np.testing.assert_allclose(low[1], [6.0, 5.0, 3.0, 3.0, 3.0])
    np.testing.assert_allclose(high[1], [9.0, 5.0, 3.0, 3.0, 3.0])
    low, high = ds.rtg_support(bank, max_timestep=1)  # t >= 1 pooled into the last slot
    np.testing.assert_allclose(low[0], [3.0, 1.5])
    np.testing.assert_allclose(high[0], [4.5, 2.5])
