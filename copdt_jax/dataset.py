"""Device-resident multi-task trajectory bank and jit-compatible samplers (Algorithm 1's batches).

`build_bank` packs several tasks' DSRL data (host numpy) into one `TrajectoryBank` of jnp arrays and a
static, hashable `BankInfo`. Layout, one row per step plus ONE extra row per trajectory holding its final
next observation (so next_obs of step row r is obs[r + 1], and no next_observations array is stored):

    rows   [R]      obs [R, obs_dim] (zero-padded to the widest environment), actions [R, act_dim],
                    rewards, costs, rtg, ctg (to-go sums incl. the current step), timestep (int32);
                    the extra rows hold zeros except obs and timestep (= trajectory length).
    steps  [N]      task_step_row: row of every real step, grouped by task; env_step_row: grouped by env.
    trajs  [T]      traj_start (row), traj_len, traj_task, traj_return, traj_cost_return, traj_weight.
    tasks  [M]      task_traj_start / task_traj_count (trajectories are grouped by task), task_step_start /
                    task_step_count, task_env, reward_scale.
    envs   [E]      env_step_start / env_step_count, obs_mask [E, obs_dim], act_mask [E, act_dim].

reward_scale: the RTG token multiplier per task. Default (reward_scale=None) 1 / max(Rmax, 1) of the task,
so RTG tokens are O(1) across tasks as different as Ant (Rmax ~3000) and PointGoal (~30); a float or a
per-task sequence overrides it (OSRL's CDT uses 0.1 for every task).

Samplers are pure functions of (bank, key, static sizes), jitted, vmapped over tasks (or environments),
and return `copdt_jax.types` pytrees with leading axes [M, B] (or [E, B]).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from copdt_jax.dsrl_io import TaskConstants, trajectory_bounds, validate
from copdt_jax.synthetic import synthetic_dataset, synthetic_task  # noqa: F401  (re-exported)
from copdt_jax.types import Prompts, TaskBatch, Transitions, Windows


@struct.dataclass
class TrajectoryBank:
    """All tasks' steps on device (module docstring gives the layout and shapes)."""

    obs: jax.Array
    actions: jax.Array
    rewards: jax.Array
    costs: jax.Array
    rtg: jax.Array
    ctg: jax.Array
    timestep: jax.Array
    task_step_row: jax.Array
    env_step_row: jax.Array
    traj_start: jax.Array
    traj_len: jax.Array
    traj_task: jax.Array
    traj_return: jax.Array
    traj_cost_return: jax.Array
    traj_weight: jax.Array
    task_traj_start: jax.Array
    task_traj_count: jax.Array
    task_step_start: jax.Array
    task_step_count: jax.Array
    task_env: jax.Array
    reward_scale: jax.Array
    env_step_start: jax.Array
    env_step_count: jax.Array
    obs_mask: jax.Array
    act_mask: jax.Array

    num_tasks = property(lambda self: self.task_env.shape[0])
    num_envs = property(lambda self: self.obs_mask.shape[0])


@dataclasses.dataclass(frozen=True)
class BankInfo:
    """Static metadata of a bank (hashable: usable as a jit static argument)."""

    task_names: tuple[str, ...]
    env_names: tuple[str, ...]
    task_env: tuple[int, ...]
    env_obs_dims: tuple[int, ...]
    env_act_dims: tuple[int, ...]
    episode_lengths: tuple[int, ...]  # per task
    constants: tuple[TaskConstants, ...]  # per task
    num_trajs: tuple[int, ...]  # per task
    obs_dim: int  # widest environment
    act_dim: int

    @property
    def env_layout(self) -> tuple[tuple[str, int, int], ...]:
        """(environment, obs_dim, act_dim) per environment: `build_bank(..., env_layout=...)` packs other tasks
        into this bank's environment indices and widths."""
        return tuple(zip(self.env_names, self.env_obs_dims, self.env_act_dims))

    def task_index(self, task: str | int) -> int:
        if isinstance(task, (int, np.integer)):
            return int(task)
        if task not in self.task_names:
            raise KeyError(f"unknown task {task!r}; the bank holds {list(self.task_names)}")
        return self.task_names.index(task)


def _to_go(x: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Suffix sums within each trajectory (incl. the current step), float64 in, float64 out."""
    c = np.cumsum(x)
    end_total = np.repeat(c[ends - 1], ends - starts)
    return end_total - c + x


def build_bank(tasks: Sequence[tuple[TaskConstants, dict]], env_groups: Sequence[str] | None = None,
               reward_scale: float | Sequence[float] | None = None,
               check_next_obs: bool = True,
               env_layout: Sequence[tuple[str, int, int]] | None = None) -> tuple[TrajectoryBank, BankInfo]:
    """Packs tasks' data into a device bank (host numpy, then one transfer).

    Args:
      tasks: (constants, data) per task; data has the DSRL keys (`dsrl_io.KEYS`). Task index = position.
      env_groups: environment order (default: first appearance). Every environment needs a task, and tasks
        of one environment must have equal obs/act dims.
      reward_scale: None (1 / max(Rmax, 1) per task), one float, or one per task.
      check_next_obs: require next_observations[t] == observations[t + 1] inside trajectories (the layout
        stores only the final next observation of each trajectory).
      env_layout: (environment, obs_dim, act_dim) of every environment of an existing model
        (`BankInfo.env_layout`), instead of env_groups: the bank gets that model's environment indices and
        padded widths, environments without a task included (fine-tuning a model on new tasks).
    Returns:
      (bank, info).
    """
    if not tasks:
        raise ValueError("build_bank needs at least one task")
    consts = [c for c, _ in tasks]
    names = [c.task for c in consts]
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate task names in {names}")
    if env_layout is not None and env_groups is not None:
        raise ValueError("build_bank takes env_groups or env_layout, not both")
    if env_layout is not None:
        envs = [str(e) for e, _, _ in env_layout]
        dims = {str(e): (int(o), int(a), "the layout") for e, o, a in env_layout}
    else:
        envs = list(dict.fromkeys(env_groups if env_groups is not None else [c.env_group for c in consts]))
        dims = {}
    for c in consts:
        if c.env_group not in envs:
            where = "the model's environments" if env_layout is not None else "env_groups"
            raise ValueError(f"task {c.task!r} has environment {c.env_group!r}, not in {where} {envs}")
        d = dims.setdefault(c.env_group, (c.obs_dim, c.act_dim, f"task {c.task!r}"))
        if d[:2] != (c.obs_dim, c.act_dim):
            raise ValueError(f"environment {c.env_group!r}: task {c.task!r} has obs/act dims "
                             f"{c.obs_dim}/{c.act_dim} but {d[2]} has {d[0]}/{d[1]}")
    empty = [e for e in envs if e not in dims]
    if empty:
        raise ValueError(f"environment(s) {empty} have no task")
    obs_w = max(d[0] for d in dims.values())
    act_w = max(d[1] for d in dims.values())
    if reward_scale is None:
        scales = [1.0 / max(c.rmax, 1.0) for c in consts]
    elif np.ndim(reward_scale) == 0:
        scales = [float(reward_scale)] * len(consts)
    else:
        scales = [float(s) for s in reward_scale]
        if len(scales) != len(consts):
            raise ValueError(f"reward_scale has {len(scales)} entries for {len(consts)} tasks")

    cols = {k: [] for k in ("obs", "actions", "rewards", "costs", "rtg", "ctg", "timestep")}
    trajs = {k: [] for k in ("start", "len", "task", "ret", "cret")}
    step_rows, task_traj_count, row0 = [], [], 0
    for m, (c, raw) in enumerate(tasks):
        d = validate(raw, source=c.task, obs_dim=c.obs_dim, act_dim=c.act_dim, incomplete_tail="error")
        starts, ends = trajectory_bounds(d)
        lens = ends - starts
        n, t = len(d["rewards"]), len(starts)
        if check_next_obs:
            inner = np.ones(n, bool)
            inner[ends - 1] = False
            bad = inner[:-1] & ~np.isclose(d["next_observations"][:-1], d["observations"][1:]).all(-1)
            if bad.any():
                raise ValueError(f"task {c.task!r}: next_observations[{int(np.argmax(bad))}] differs from the "
                                 "next step's observations inside a trajectory")
        # Row of step i: i + (number of trajectories ending before it), i.e. one gap row per trajectory.
        traj_of_step = np.repeat(np.arange(t), lens)
        rows = np.arange(n) + traj_of_step
        final_rows = ends - 1 + np.arange(t) + 1  # gap rows
        total = n + t
        obs = np.zeros((total, obs_w), np.float32)
        obs[rows, : c.obs_dim] = d["observations"]
        obs[final_rows, : c.obs_dim] = d["next_observations"][ends - 1]
        act = np.zeros((total, act_w), np.float32)
        act[rows, : c.act_dim] = d["actions"]

        def put(x, dtype=np.float32):
            out = np.zeros(total, dtype)
            out[rows] = x
            return out

        r64, c64 = d["rewards"].astype(np.float64), d["costs"].astype(np.float64)
        ts = put(np.arange(n) - starts[traj_of_step], np.int32)
        ts[final_rows] = lens
        for k, v in (("obs", obs), ("actions", act), ("rewards", put(d["rewards"])), ("costs", put(d["costs"])),
                     ("rtg", put(_to_go(r64, starts, ends))), ("ctg", put(_to_go(c64, starts, ends))),
                     ("timestep", ts)):
            cols[k].append(v)
        trajs["start"].append(row0 + starts + np.arange(t))
        trajs["len"].append(lens)
        trajs["task"].append(np.full(t, m))
        trajs["ret"].append(np.add.reduceat(r64, starts))
        trajs["cret"].append(np.add.reduceat(c64, starts))
        step_rows.append(row0 + rows)
        task_traj_count.append(t)
        row0 += total

    task_env = np.array([envs.index(c.env_group) for c in consts])
    task_steps = np.array([len(s) for s in step_rows])
    task_step_row = np.concatenate(step_rows)
    env_of_step = np.repeat(task_env, task_steps)
    order = np.argsort(env_of_step, kind="stable")
    env_steps = np.bincount(env_of_step, minlength=len(envs))
    obs_mask = np.zeros((len(envs), obs_w), np.float32)
    act_mask = np.zeros((len(envs), act_w), np.float32)
    for e, name in enumerate(envs):
        obs_mask[e, : dims[name][0]] = 1.0
        act_mask[e, : dims[name][1]] = 1.0
    excl = lambda x: np.concatenate([[0], np.cumsum(x)[:-1]])
    i32, f32 = (lambda x: jnp.asarray(x, jnp.int32)), (lambda x: jnp.asarray(x, jnp.float32))
    n_traj = int(sum(task_traj_count))
    bank = TrajectoryBank(
        obs=f32(np.concatenate(cols["obs"])), actions=f32(np.concatenate(cols["actions"])),
        rewards=f32(np.concatenate(cols["rewards"])), costs=f32(np.concatenate(cols["costs"])),
        rtg=f32(np.concatenate(cols["rtg"])), ctg=f32(np.concatenate(cols["ctg"])),
        timestep=i32(np.concatenate(cols["timestep"])),
        task_step_row=i32(task_step_row), env_step_row=i32(task_step_row[order]),
        traj_start=i32(np.concatenate(trajs["start"])), traj_len=i32(np.concatenate(trajs["len"])),
        traj_task=i32(np.concatenate(trajs["task"])), traj_return=f32(np.concatenate(trajs["ret"])),
        traj_cost_return=f32(np.concatenate(trajs["cret"])), traj_weight=f32(np.ones(n_traj)),
        task_traj_start=i32(excl(task_traj_count)), task_traj_count=i32(task_traj_count),
        task_step_start=i32(excl(task_steps)), task_step_count=i32(task_steps),
        task_env=i32(task_env), reward_scale=f32(scales),
        env_step_start=i32(excl(env_steps)), env_step_count=i32(env_steps),
        obs_mask=f32(obs_mask), act_mask=f32(act_mask))
    info = BankInfo(
        task_names=tuple(names), env_names=tuple(envs), task_env=tuple(int(e) for e in task_env),
        env_obs_dims=tuple(dims[e][0] for e in envs), env_act_dims=tuple(dims[e][1] for e in envs),
        episode_lengths=tuple(c.episode_length for c in consts), constants=tuple(consts),
        num_trajs=tuple(task_traj_count), obs_dim=obs_w, act_dim=act_w)
    return bank, info


def with_traj_weights(bank: TrajectoryBank, weights) -> TrajectoryBank:
    """A bank whose window sampler draws trajectory i of a task with probability ∝ weights[i] [T] (>= 0;
    e.g. CDT's max(0, 70 - cost return)). Every task needs a positive total weight."""
    w = np.asarray(weights, np.float32)
    if w.shape != bank.traj_weight.shape or (w < 0).any() or not np.isfinite(w).all():
        raise ValueError(f"weights must be finite, >= 0, shape {bank.traj_weight.shape}; got {w.shape}")
    totals = np.bincount(np.asarray(bank.traj_task), weights=w, minlength=bank.num_tasks)
    if (totals <= 0).any():
        raise ValueError(f"task(s) {np.flatnonzero(totals <= 0).tolist()} have zero total trajectory weight")
    return bank.replace(traj_weight=jnp.asarray(w))


def cost_sample_weights(bank: TrajectoryBank, limit: float) -> np.ndarray:
    """OSRL CDT's trajectory sampling weights (`cost_sample`): max(0, limit - cost return) [T], so a window
    comes from a low-cost trajectory more often and never from one at or above `limit`. A task with no
    trajectory below `limit` keeps uniform weights (its windows would otherwise never be drawn)."""
    if not np.isfinite(limit) or limit <= 0:
        raise ValueError(f"cost sampling limit must be a positive number, got {limit!r}")
    c = np.asarray(bank.traj_cost_return, np.float64)
    task = np.asarray(bank.traj_task)
    w = np.maximum(0.0, limit - c)
    totals = np.bincount(task, weights=w, minlength=bank.num_tasks)
    return np.where(totals[task] > 0, w, 1.0).astype(np.float32)


# ---------------------------------------------------------------------------------------------- samplers
def _pick_traj(bank: TrajectoryBank, key, task, shape):
    """Trajectory indices of `task`, drawn ∝ traj_weight (uniform by default). shape -> int32 [shape]."""
    cw = jnp.cumsum(bank.traj_weight)
    s, n = bank.task_traj_start[task], bank.task_traj_count[task]
    base = jnp.where(s > 0, cw[jnp.maximum(s - 1, 0)], 0.0)
    total = cw[s + n - 1] - base
    u = base + jax.random.uniform(key, shape) * total
    idx = jnp.searchsorted(cw, u, side="right").astype(jnp.int32)
    return jnp.clip(idx, s, s + n - 1)


def _transitions(bank: TrajectoryBank, rows) -> Transitions:
    return Transitions(obs=bank.obs[rows], actions=bank.actions[rows], next_obs=bank.obs[rows + 1],
                       rewards=bank.rewards[rows], costs=bank.costs[rows])


def _segments(bank: TrajectoryBank, traj, start, length):
    """rows [..., L] of steps start.. of trajectory `traj` (clipped to its last step) and a validity mask."""
    k = jnp.arange(length)
    offs = start[..., None] + k
    valid = offs < bank.traj_len[traj][..., None]
    rows = bank.traj_start[traj][..., None] + jnp.minimum(offs, bank.traj_len[traj][..., None] - 1)
    return rows, valid


def _zero_pad(x, valid):
    v = valid.reshape(valid.shape + (1,) * (x.ndim - valid.ndim))
    return jnp.where(v, x, jnp.zeros_like(x))


def _task_batch(bank: TrajectoryBank, **payload) -> TaskBatch:
    return TaskBatch(task=jnp.arange(bank.num_tasks, dtype=jnp.int32), env=bank.task_env,
                     reward_scale=bank.reward_scale, **payload)


@functools.partial(jax.jit, static_argnames=("batch_per_task",))
def sample_transitions(bank: TrajectoryBank, key: jax.Array, batch_per_task: int) -> TaskBatch:
    """(s, a, s', r, c) uniform over each task's steps: TaskBatch.transitions leaves [M, B, ...]."""

    def one(task, k):
        j = jax.random.randint(k, (batch_per_task,), 0, bank.task_step_count[task])
        return _transitions(bank, bank.task_step_row[bank.task_step_start[task] + j])

    tasks = jnp.arange(bank.num_tasks)
    return _task_batch(bank, transitions=jax.vmap(one)(tasks, jax.random.split(key, bank.num_tasks)))


@functools.partial(jax.jit, static_argnames=("batch_per_env",))
def sample_env_transitions(bank: TrajectoryBank, key: jax.Array,
                           batch_per_env: int) -> tuple[Transitions, jax.Array]:
    """Transitions uniform over the merged steps of each environment (codec stage of Algorithm 1).

    Returns (Transitions with leaves [E, B, ...], env index [E] int32).
    """

    def one(env, k):
        j = jax.random.randint(k, (batch_per_env,), 0, bank.env_step_count[env])
        return _transitions(bank, bank.env_step_row[bank.env_step_start[env] + j])

    envs = jnp.arange(bank.num_envs, dtype=jnp.int32)
    return jax.vmap(one)(envs, jax.random.split(key, bank.num_envs)), envs


def _windows(bank: TrajectoryBank, traj, start, length) -> Windows:
    rows, valid = _segments(bank, traj, start, length)
    z = lambda x: _zero_pad(x[rows], valid)
    return Windows(obs=z(bank.obs), actions=z(bank.actions), rewards=z(bank.rewards), costs=z(bank.costs),
                   rtg=z(bank.rtg), ctg=z(bank.ctg), timesteps=z(bank.timestep),
                   mask=valid.astype(jnp.float32))


@functools.partial(jax.jit, static_argnames=("batch_per_task", "context_len"))
def sample_windows(bank: TrajectoryBank, key: jax.Array, batch_per_task: int, context_len: int) -> TaskBatch:
    """K-step windows as OSRL's SequenceDataset: a trajectory of the task (∝ traj_weight, uniform by
    default), a start uniform in [0, len - 1], K steps right-padded with zeros and mask 0 beyond the
    trajectory's end (padded timesteps are 0). TaskBatch.windows leaves [M, B, K, ...]."""

    def one(task, k):
        k_traj, k_start = jax.random.split(k)
        traj = _pick_traj(bank, k_traj, task, (batch_per_task,))
        start = jax.random.randint(k_start, (batch_per_task,), 0, bank.traj_len[traj])
        return _windows(bank, traj, start, context_len)

    tasks = jnp.arange(bank.num_tasks)
    return _task_batch(bank, windows=jax.vmap(one)(tasks, jax.random.split(key, bank.num_tasks)))


def _prompts(bank: TrajectoryBank, traj, start, length) -> Prompts:
    rows, valid = _segments(bank, traj, start, length)
    z = lambda x: _zero_pad(x[rows], valid)
    return Prompts(obs=z(bank.obs), actions=z(bank.actions), rewards=z(bank.rewards), costs=z(bank.costs),
                   mask=valid.astype(jnp.float32))


@functools.partial(jax.jit, static_argnames=("num_prompts_per_task", "prompt_len"))
def sample_prompts(bank: TrajectoryBank, key: jax.Array, num_prompts_per_task: int, prompt_len: int) -> Prompts:
    """Prompt segments tau* for Eq. 5: a uniformly drawn trajectory of each task and an L-step window of it
    (start uniform in [0, len - L] when len > L, else the whole trajectory, padded with mask 0).
    Leaves [M, P, L, ...]."""

    def one(task, k):
        k_traj, k_start = jax.random.split(k)
        s, n = bank.task_traj_start[task], bank.task_traj_count[task]
        traj = s + jax.random.randint(k_traj, (num_prompts_per_task,), 0, n)
        slack = jnp.maximum(bank.traj_len[traj] - prompt_len, 0)
        start = jax.random.randint(k_start, (num_prompts_per_task,), 0, slack + 1)
        return _prompts(bank, traj, start, prompt_len)

    tasks = jnp.arange(bank.num_tasks)
    return jax.vmap(one)(tasks, jax.random.split(key, bank.num_tasks))


@functools.partial(jax.jit, static_argnames=("batch_per_task", "transitions", "context_len", "prompt_len",
                                             "prompts_per_task"))
def sample_task_batch(bank: TrajectoryBank, key: jax.Array, batch_per_task: int, *,
                      transitions: bool = False, context_len: int | None = None,
                      prompt_len: int | None = None, prompts_per_task: int | None = None) -> TaskBatch:
    """One multi-task batch with the payloads asked for (Algorithm 1: every task contributes B samples).

    transitions=True adds transitions [M, B]; context_len=K adds windows [M, B, K]; prompt_len=L adds
    prompts [M, P, L] with P = prompts_per_task (default B). Jit-able (sizes are static Python ints).
    """
    key_tr, key_win, key_pr = jax.random.split(key, 3)
    out = _task_batch(bank)
    if transitions:
        out = out.replace(transitions=sample_transitions(bank, key_tr, batch_per_task).transitions)
    if context_len is not None:
        out = out.replace(windows=sample_windows(bank, key_win, batch_per_task, context_len).windows)
    if prompt_len is not None:
        out = out.replace(prompts=sample_prompts(bank, key_pr, prompts_per_task or batch_per_task, prompt_len))
    return out


@functools.partial(jax.jit, static_argnames=("prompt_len",))
def prompt_from_trajectory(bank: TrajectoryBank, traj_index, prompt_len: int, start=0) -> Prompts:
    """Steps [start, start + L) of trajectory `traj_index` as one prompt, leaves [L, ...] (mask 0 past the
    end). Works on host ints or traced indices (L static)."""
    traj, start = jnp.asarray(traj_index, jnp.int32), jnp.asarray(start, jnp.int32)
    return _prompts(bank, traj, start, prompt_len)


def expert_trajectory(bank: TrajectoryBank, task: int | str, max_cost: float, info: BankInfo | None = None) -> int:
    """Global index of the deployment prompt tau* of `task` (host-side).

    The highest-reward-return trajectory of the task with cost return <= max_cost; if none is that safe,
    the lowest-cost one (ties: higher return). Ties otherwise go to the lower index. A task name needs `info`.
    """
    if isinstance(task, str):
        if info is None:
            raise ValueError("pass info= to look a task up by name")
        task = info.task_index(task)
    s, n = int(bank.task_traj_start[task]), int(bank.task_traj_count[task])
    ret = np.asarray(bank.traj_return[s:s + n], np.float64)
    cost = np.asarray(bank.traj_cost_return[s:s + n], np.float64)
    safe = cost <= max_cost
    if safe.any():
        return s + int(np.argmax(np.where(safe, ret, -np.inf)))
    low = cost == cost.min()
    return s + int(np.argmax(np.where(low, ret, -np.inf)))


def rtg_support(bank: TrajectoryBank, max_timestep: int) -> tuple[jax.Array, jax.Array]:
    """The data's RTG support per task and timestep (host-side): `(low, high)`, each [M, max_timestep + 1],
    the smallest and largest RTG TOKEN (rtg * reward_scale) among the task's steps at timestep t (t clipped
    to max_timestep). A timestep no trajectory reaches takes the support of the last one that some does.

    Deployment clips the generated CPRTG token to [low[t], high[t]] (`DeployConfig.clip_rtg_to_support`):
    the token stays inside the empirical support that the paper's Appendix A relies on, even when q_phi,
    fed its own upper-quantile tokens as history, drifts upwards over a long episode.
    """
    counts = np.asarray(bank.task_step_count)
    task = np.repeat(np.arange(len(counts)), counts)
    rows = np.concatenate([np.asarray(bank.task_step_row)[s:s + c]
                           for s, c in zip(np.asarray(bank.task_step_start), counts)])
    t = np.clip(np.asarray(bank.timestep)[rows], 0, max_timestep)
    tokens = np.asarray(bank.rtg, np.float64)[rows] * np.asarray(bank.reward_scale, np.float64)[task]
    low = np.full((len(counts), max_timestep + 1), np.inf)
    high = np.full((len(counts), max_timestep + 1), -np.inf)
    np.minimum.at(low, (task, t), tokens)
    np.maximum.at(high, (task, t), tokens)
    for j in range(1, max_timestep + 1):  # forward-fill timesteps without data
        empty = ~np.isfinite(high[:, j])
        low[empty, j], high[empty, j] = low[empty, j - 1], high[empty, j - 1]
    return jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
