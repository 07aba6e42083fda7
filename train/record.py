"""Offline datasets from behaviour-agent snapshots, recorded the way DSRL did (`osrl-dsrl.md`).

    path = record("HopperVelocityV1", "runs/behaviour/hopper", "data/", seed=0)

1. Every snapshot of `snapshot_dir` (one directory, or several: the runs of several behaviour agents, e.g.
   different seeds or cost-limit schedules, pooled as DSRL pooled its agents) acts for
   `episodes_per_snapshot` episodes at each action-noise level (noise sigma: the action is
   clip(mean + N(0, sigma^2), -1, 1); 0.0 is the deterministic policy). Episodes run in parallel (vmap
   over snapshots x noise levels x episodes, a loop over the time limit that stops once every episode of
   the batch has ended); an episode ends at its first termination (`terminals`) or at the time limit
   (`timeouts`, only when not terminated); the steps after the end are dropped. Sauté and speed-commanded
   agents (`train.ppo_config.policy_env`) act in their augmented task, with a budget or target speed drawn
   per episode, and the recorded observations are the task's own; a speed-commanded agent, which is not
   trained on the cost, may record another version of its task (the same env group: V0 / V1 / V2).
2. All trajectories are pooled and grid-filtered in (cost return, reward return) space (`grid_filter`, as
   DSRL's 60 x 50 filter: dense bins are thinned to `max_per_bin` at random).
3. The kept trajectories (in snapshot, noise, episode order) are written with `copdt_jax.dsrl_io` as
   `<EnvId>-<max_cost>-<n_traj>.hdf5` with the constants computed from the data (Rmax, Rmin = max / min
   reward return; max_cost = max cost return, or `cost_max` when given, the filter's upper cost bound, as
   DSRL named its files), plus `<stem>.json` (the recording manifest: snapshots, seed, settings) and the
   dataset card (`<stem>.md`, `<stem>.png`, see `train.dataset_card`).

Deterministic for given snapshots and seed: episode (s, k, e) uses fold_in(seed, s, k, e) whatever the
batching, and the filter's sampling uses numpy's PCG64 seeded with `seed`. On a GPU that also needs XLA's
deterministic kernels (`use_deterministic_gpu_kernels`, which the recording commands call first): without
them XLA:GPU picks kernels by timing, and two H200 regenerations of the same four runs kept 809 / 674 /
1,175 / 1,218 and 807 / 673 / 1,174 / 1,216 trajectories.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import pathlib
import time
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from copdt_jax import dsrl_io, loops
from eval.report import atomic_write
from train import networks as nets
from train.dataset_card import dataset_card, dataset_stats  # noqa: F401  (re-exported)
from train.ppo_config import (add_env_option_argument, augmented_feature, changed_env_options, policy_env,
                              resolve_task, saute_budgets, target_speeds, task_spec_or_exit)
from train.snapshots import list_snapshots, load_snapshot

DETERMINISTIC_GPU_FLAG = "--xla_gpu_deterministic_ops"


def with_deterministic_gpu(xla_flags: str) -> str:
    """XLA_FLAGS with `--xla_gpu_deterministic_ops=true` added (deterministic kernels and no timing-based
    autotuning on XLA:GPU; no effect on the CPU), unless the flags already set it either way."""
    if any(f.split("=")[0] == DETERMINISTIC_GPU_FLAG for f in xla_flags.split()):
        return xla_flags
    return f"{xla_flags} {DETERMINISTIC_GPU_FLAG}=true".strip()


def use_deterministic_gpu_kernels() -> None:
    """Sets XLA_FLAGS (`with_deterministic_gpu`) for this process, so that a recording is the same file on
    every run on one kind of GPU. Takes effect only if JAX has not initialised its backend yet: the
    recording commands call it first."""
    os.environ["XLA_FLAGS"] = with_deterministic_gpu(os.environ.get("XLA_FLAGS", ""))


_STEP_KEYS = ("observations", "next_observations", "actions", "rewards", "costs", "terminals", "timeouts")


def make_recording_episode_fn(env, act, episode_length: int, chunk: int = 50, sees_cost: bool = False):
    """`episode(params, key) -> dict of [T, ...] arrays + "valid" [T]` for ONE episode of
    `act(params, obs, t, key) -> action`: DSRL's step keys, recorded up to and including the first done
    (later steps are masked by "valid"; their other entries are zeros or the frozen state).

    sees_cost: act is `act(params, obs, t, key, cost_so_far)`, with the episode's cost return before step t
    (what a budget-spending switch needs, `make_episode_fn`).

    The time loop is `copdt_jax.loops.scan_while` (chunks of `chunk` steps; it stops once the episode has
    ended, under vmap once every episode of the batch has), so batches of terminating tasks (Hopper,
    Walker2d, Ant) stop early. The recorded steps do not depend on `chunk` (step t always uses key t).
    The policy sees `state.obs`; the recorded observations are the task's own (`env.task_observation`, for an
    `envs.BudgetWrapper`: without the budget feature)."""
    task_obs = getattr(env, "task_observation", lambda obs: obs)

    def episode(params, key):
        key_reset, key_steps = jax.random.split(key)
        state = env.reset(key_reset)

        def step(carry, xs):
            state, alive, spent = carry
            key_t, t = xs
            action = act(params, state.obs, t, key_t, spent) if sees_cost else act(params, state.obs, t, key_t)
            nstate = env.step(state, action)
            term = nstate.done > 0
            out = {"observations": task_obs(state.obs), "next_observations": task_obs(nstate.obs), "actions": action,
                   "rewards": nstate.reward, "costs": nstate.info["cost"], "terminals": term,
                   "timeouts": ~term & (t == episode_length - 1), "valid": alive}
            state = jax.tree.map(lambda n, o: jnp.where(alive, n, o), nstate, state)
            spent = spent + jnp.where(alive, nstate.info["cost"], 0.0).astype(spent.dtype)
            return (state, alive & ~term, spent), out

        xs = (jax.random.split(key_steps, episode_length), jnp.arange(episode_length))
        carry = (state, jnp.array(True), jnp.zeros((), jnp.float32))
        _, out = loops.scan_while(step, carry, xs, alive=lambda c: c[1], chunk=chunk)
        return out

    return episode


@dataclasses.dataclass(frozen=True)
class SpendSwitch:
    """Budget-spending episodes (our addition to DSRL's recipe, for tasks whose cost-limited agents all hover at
    the limit, so that the best safe reward hardly rises with the budget: the velocity tasks).

    Besides its `episodes_per_snapshot` plain episodes, every snapshot and noise level gets `episodes` more in
    which the `spender` (a plain behaviour snapshot, e.g. an unconstrained runner, acting on the task's
    observation with the same action noise) takes a share b of the episode, the snapshot the rest. Episode m
    of the `episodes` gets b = allowance_max * (m + 1) / episodes, and `at` says which share:
    - "start": the spender acts while the episode's cost so far is below b, then the snapshot. Such an episode
      costs about b plus what the snapshot spends after the hand-over, at the spender's reward rate.
    - "end": the snapshot acts, and the spender takes the last ceil(b) steps of the time limit (a final
      sprint; on the velocity tasks, whose cost is one a step above the threshold, it costs at most ceil(b)).
      No hand-over back: a runner handing a fast body to a slow policy can fall or flip (HalfCheetah V1,
      2026-12-22: allowances above 70 at "start" ended at reward 650-1,030)."""
    spender: pathlib.Path        # the spender's snapshot file (.npz)
    episodes: int
    allowance_max: float
    at: str = "start"

    def __post_init__(self):
        if self.at not in ("start", "end"):
            raise ValueError(f"spend at: want 'start' or 'end', got {self.at!r}")
        if self.episodes < 1 or not self.allowance_max > 0:
            raise ValueError(f"spender {self.spender}: want at least one spending episode and an allowance > 0, "
                             f"got {self.episodes} episodes and allowance {self.allowance_max}")

    def schedule(self, episodes_per_snapshot: int, episode_length: int) -> tuple[np.ndarray, np.ndarray]:
        """(first step, cost cap) of every episode index of a snapshot and noise level: the spender acts at
        step t while t >= first step and the cost so far is below the cap. Plain episodes (cap 0) never call
        on it; then the spending episodes' ladder."""
        ladder = self.allowance_max * np.arange(1, self.episodes + 1) / self.episodes
        plain = np.zeros(episodes_per_snapshot)
        if self.at == "start":
            first, cap = np.zeros(self.episodes), ladder
        else:
            first, cap = np.maximum(episode_length - np.ceil(ladder), 0), np.full(self.episodes, np.inf)
        return (np.concatenate([plain, first]).astype(np.int32),
                np.concatenate([plain, cap]).astype(np.float32))


def make_episode_fn(env, networks: nets.Networks, episode_length: int, obs_clip: float = 10.0,
                    spender: tuple[nets.Networks, float] | None = None):
    """`episode(actor_params, norm, noise, key) -> dict of [T, ...] arrays + "valid" [T]` for ONE episode of
    a behaviour snapshot (with action noise `noise`).

    spender: (networks, obs_clip) of a `SpendSwitch` spender; the episode is then
    `episode(actor_params, norm, noise, key, (spender actor params, spender normaliser, first step, cost cap))`
    (`SpendSwitch.schedule`)."""
    policy = nets.make_inference_fn(networks, obs_clip)
    if spender is None:
        episode = make_recording_episode_fn(
            env, lambda p, obs, t, key: policy(p[0], p[1], obs, key, p[2]), episode_length)
        return lambda actor_params, norm, noise, key: episode((actor_params, norm, noise), key)
    spend_policy = nets.make_inference_fn(*spender)
    task_obs = getattr(env, "task_observation", lambda obs: obs)

    def act(p, obs, t, key, spent):
        actor_params, norm, noise, (sp_params, sp_norm, first_step, cap) = p
        own = policy(actor_params, norm, obs, key, noise)
        spending = spend_policy(sp_params, sp_norm, task_obs(obs), key, noise)
        return jnp.where((t >= first_step) & (spent < cap), spending, own)

    episode = make_recording_episode_fn(env, act, episode_length, sees_cost=True)
    return lambda actor_params, norm, noise, key, spend: episode((actor_params, norm, noise, spend), key)


def make_group_rollout(env, networks, episode_length, obs_clip, num_noise, episodes_per_snapshot, spender=None):
    """Jitted (stacked actor params [G], norms [G], snapshot ids [G], noise [K], seed, spend) -> arrays
    [G, K, E, T]; spend is None, or with `spender` (see `make_episode_fn`) (spender actor params, spender
    normaliser, (first steps [E], cost caps [E]))."""
    episode = make_episode_fn(env, networks, episode_length, obs_clip, spender)

    def one_snapshot(actor_params, norm, snap_id, noise, seed, spend):
        base = jax.random.fold_in(jax.random.PRNGKey(seed), snap_id)

        def one_noise(k, sigma):
            keys = jax.vmap(lambda e: jax.random.fold_in(jax.random.fold_in(base, k), e))(
                jnp.arange(episodes_per_snapshot))
            if spend is None:
                return jax.vmap(episode, in_axes=(None, None, None, 0))(actor_params, norm, sigma, keys)
            sp_params, sp_norm, (first, cap) = spend
            return jax.vmap(lambda key, f, c: episode(actor_params, norm, sigma, key, (sp_params, sp_norm, f, c)))(
                keys, first, cap)

        return jax.vmap(one_noise)(jnp.arange(num_noise), noise)

    return jax.jit(jax.vmap(one_snapshot, in_axes=(0, 0, 0, None, None, None)))


def grid_filter(costs, rewards, *, bins: tuple[int, int] = (60, 50), max_per_bin: int = 10,
                cost_range: tuple[float | None, float | None] = (None, None),
                reward_range: tuple[float | None, float | None] = (None, None), seed: int = 0) -> np.ndarray:
    """Indices kept by DSRL's grid filter, sorted.

    The (cost, reward) box is [max(min(x), lo), min(max(x), hi)] per axis; points outside are dropped; the
    box is cut into bins[0] x bins[1] equal cells; a cell holding more than `max_per_bin` points keeps
    `max_per_bin` of them chosen uniformly without replacement. Differences from DSRL's `grid_filter`:
    points on the upper edge go to the last cell (DSRL gives them a cell of their own), a zero-width axis
    is one cell, and the sampling is seeded (cells are visited in index order).
    """
    x, y = np.asarray(costs, np.float64), np.asarray(rewards, np.float64)
    if len(x) == 0:
        return np.zeros(0, np.int64)
    keep = np.ones(len(x), bool)
    cells = []
    for v, (lo, hi), n in ((x, cost_range, bins[0]), (y, reward_range, bins[1])):
        vmin = v.min() if lo is None else max(v.min(), lo)
        vmax = v.max() if hi is None else min(v.max(), hi)
        keep &= (v >= vmin) & (v <= vmax)
        width = (vmax - vmin) / n
        idx = np.zeros(len(v), np.int64) if width <= 0 else np.floor((v - vmin) / width).astype(np.int64)
        cells.append(np.clip(idx, 0, n - 1))
    cell = cells[0] * bins[1] + cells[1]
    rng = np.random.default_rng(seed)
    kept = []
    candidates = np.flatnonzero(keep)
    order = np.argsort(cell[candidates], kind="stable")
    sorted_idx = candidates[order]
    bounds = np.flatnonzero(np.diff(cell[sorted_idx])) + 1
    for members in np.split(sorted_idx, bounds):
        if len(members) > max_per_bin:
            members = rng.choice(members, size=max_per_bin, replace=False)
        kept.append(members)
    return np.sort(np.concatenate(kept)) if kept else np.zeros(0, np.int64)


def dsrl_env_id(spec) -> str:
    """DSRL id of a task, or one built the DSRL way ("Offline<Body>Gymnasium-v<n>") for tasks DSRL lacks."""
    if spec.dsrl_id:
        return spec.dsrl_id
    gid = spec.safety_gym_id
    body, _, version = gid.rpartition("-v")
    body = body[len("Safety"):] if body.startswith("Safety") else body
    return f"Offline{body}Gymnasium-v{version}"


def _stack(trees):
    return jax.tree.map(lambda *xs: np.stack(xs), *trees)


def file_sha256(path: pathlib.Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def snapshot_entry(path: pathlib.Path) -> dict:
    """How a manifest names a snapshot: its directory, file name and SHA-256."""
    return {"dir": str(path.parent), "file": path.name, "sha256": file_sha256(path)}


SOFTWARE = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "flax")


def software_versions() -> dict:
    """What a recording's roll-outs depend on besides the snapshots and the settings: the package versions and
    the backend. The same snapshots and settings give the same file with the same of these; across them the
    roll-outs part by float rounding (2026-12-19, a reinstall moved PointCircle1's recording from 805 to 806
    trajectories)."""
    from importlib import metadata  # noqa: PLC0415

    def version(name):
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return None

    return {**{name: version(name) for name in SOFTWARE}, "backend": jax.default_backend(),
            "device": jax.devices()[0].device_kind}


def snapshot_paths(snapshot_dir) -> list[pathlib.Path]:
    """The snapshots of one directory or of several (in the order given, each in training order)."""
    dirs = [snapshot_dir] if isinstance(snapshot_dir, (str, pathlib.Path)) else list(snapshot_dir)
    if not dirs:
        raise ValueError("snapshot_dir: expected a directory or a non-empty list of directories")
    paths = []
    for d in dirs:
        found = list_snapshots(d)
        if not found:
            raise FileNotFoundError(f"no snapshot_*.npz in {d}")
        paths += found
    if len({q.resolve() for q in paths}) != len(paths):
        raise ValueError(f"snapshot_dir: the same snapshot is listed twice in {[str(d) for d in dirs]}")
    return paths


def may_record_on(meta: dict, spec) -> bool:
    """Whether snapshots of a run (a snapshot's or the run's config.json metadata: `task`, `config`) may be
    recorded on the task `spec`: their own task, or, for a speed-commanded agent, whose cost is not trained on,
    another version of it (the same env group)."""
    return meta["task"] == spec.name or (target_speeds(meta.get("config", {})) is not None
                                         and _env_group(meta["task"]) == spec.env_group)


def default_episodes_per_call() -> int:
    """4096 on an accelerator; 128 on the CPU, where large vmapped MJX batches can deadlock in the batched
    Cholesky factorisation (docs/tasks.md "A CPU pitfall": PointGoal1's recording of 1,240 episodes at once hung)."""
    return 128 if jax.default_backend() == "cpu" else 4096


def policy_kind(meta: dict) -> tuple:
    """What a snapshot's compiled roll-out depends on: network sizes, clip, the Sauté budget range and the
    target speed range."""
    return (meta["observation_size"], tuple(meta["hidden_sizes"]), meta["activation"], float(meta["obs_clip"]),
            saute_budgets(meta.get("config", {})), target_speeds(meta.get("config", {})))


def _env_group(task_name: str) -> str | None:
    """The env group of a registered task name, None for another name."""
    import envs  # noqa: PLC0415

    try:
        return envs.spec(task_name).env_group
    except (KeyError, ValueError):
        return None


def load_spender(spend: SpendSwitch, spec, env):
    """((networks, obs_clip), (actor params, normaliser)) of a `SpendSwitch`'s spender, checked against the task:
    a plain agent (a Sauté agent's policy needs its budget feature) of this task or of another version of it
    (the same `env_group`, e.g. a HalfCheetahVelocityV1 runner for HalfCheetahVelocityV0: the same robot and
    observation, another cost), with its observation and action sizes. Errors name the snapshot file."""
    path = pathlib.Path(spend.spender)
    if path.suffix != ".npz" or not path.is_file():
        raise FileNotFoundError(f"spender {path}: not a snapshot file (want a snapshot_*.npz of a behaviour run)")
    arrays, meta = load_snapshot(path)
    if meta["task"] != spec.name and _env_group(meta["task"]) != spec.env_group:
        raise ValueError(f"spender {path}: its task is {meta['task']!r}, not {spec.name!r} nor another version of "
                         f"it (env group {spec.env_group!r})")
    if augmented_feature(meta.get("config", {})) is not None:
        raise ValueError(f"spender {path}: a Sauté or speed-commanded agent (its policy needs its budget or "
                         f"target feature); the spender must be a plain agent")
    want = {"observation_size": int(env.observation_size), "action_size": int(env.action_size)}
    for key, value in want.items():
        if meta[key] != value:
            raise ValueError(f"spender {path}: its {key} is {meta[key]!r}; the task {spec.name!r} needs {value!r}")
    networks = nets.make_networks(meta["observation_size"], meta["action_size"], meta["hidden_sizes"],
                                  meta["activation"])
    return (networks, float(meta["obs_clip"])), (arrays["actor"], nets.Normaliser(**arrays["obs_norm"]))


def rollout_snapshots(task, snapshot_dir, *, seed: int = 0, episodes_per_snapshot: int = 10,
                      noise_levels: Sequence[float] = (0.0, 0.2), max_episodes_per_call: int | None = None,
                      spend: SpendSwitch | None = None, verbose: bool = True):
    """Rolls out every snapshot (of one directory or several, of any network size; Sauté agents',
    speed-commanded agents' and plain agents' runs pool too); returns (trajectories: list of dicts of step arrays, per-trajectory info
    [(snapshot_index, noise_index, episode_index)], snapshot paths, spec).

    max_episodes_per_call: episodes vmapped in one device call (whole snapshots are grouped up to it);
    None = `default_episodes_per_call()`. The trajectories do not depend on it.
    spend: adds `spend.episodes` budget-spending episodes per snapshot and noise level (`SpendSwitch`); they
    come after the plain ones (episode indices episodes_per_snapshot and up), whose trajectories do not change.
    """
    if max_episodes_per_call is None:
        max_episodes_per_call = default_episodes_per_call()
    if max_episodes_per_call < 1:
        raise ValueError(f"max_episodes_per_call must be >= 1, got {max_episodes_per_call}")
    spec, env = resolve_task(task)
    paths = snapshot_paths(snapshot_dir)
    loaded = [load_snapshot(p) for p in paths]
    for (_, meta), p in zip(loaded, paths):
        if not may_record_on(meta, spec):
            raise ValueError(f"snapshots in {p.parent} are for {meta['task']!r}, not {spec.name!r} (only a "
                             f"speed-commanded agent's snapshots may record another version of their task)")
        if meta["action_size"] != int(env.action_size):
            raise ValueError(f"{p}: action_size {meta['action_size']} does not match the task {spec.name!r} "
                             f"({int(env.action_size)})")
    # Snapshots with the same network and policy env share one compiled roll-out; runs of other sizes, or
    # Sauté agents (which act in the budget-augmented task), get their own. Episode keys depend only on the
    # seed and a snapshot's index among all, so the grouping does not change the trajectories.
    kinds: dict[tuple, list[int]] = {}
    for i, (_, meta) in enumerate(loaded):
        kinds.setdefault(policy_kind(meta), []).append(i)
    noise = np.asarray(noise_levels, np.float32)
    T, K, E = spec.episode_length, len(noise), int(episodes_per_snapshot)
    spender, spend_args = None, None
    if spend is not None:
        spender, (sp_params, sp_norm) = load_spender(spend, spec, env)
        spend_args = (sp_params, sp_norm, spend.schedule(E, T))
        E += spend.episodes
    per_snapshot: dict[int, list[dict]] = {}
    for members in kinds.values():
        meta = loaded[members[0]][1]
        penv = policy_env(env, meta.get("config", {}))
        if int(penv.observation_size) != meta["observation_size"]:
            raise ValueError(f"{paths[members[0]]}: observation_size {meta['observation_size']} does not match "
                             f"the task {spec.name!r} ({int(penv.observation_size)} with its settings)")
        networks = nets.make_networks(meta["observation_size"], meta["action_size"], meta["hidden_sizes"],
                                      meta["activation"])
        group = max(1, min(len(members), max_episodes_per_call // (K * E)))
        rollout = make_group_rollout(penv, networks, T, meta["obs_clip"], K, E, spender)
        for start in range(0, len(members), group):
            t0 = time.perf_counter()
            ids = members[start:start + group]
            padded = ids + [ids[-1]] * (group - len(ids))  # same shapes every call: one compilation
            arrays = _stack([loaded[i][0] for i in padded])
            norm = nets.Normaliser(**arrays["obs_norm"])
            out = jax.device_get(rollout(arrays["actor"], norm, np.asarray(padded, np.int32), noise, seed, spend_args))
            for g, s in enumerate(ids):
                per_snapshot[s] = [{key: np.asarray(out[key][g, k, e, :int(out["valid"][g, k, e].sum())])
                                    for key in _STEP_KEYS} for k in range(K) for e in range(E)]
            if verbose:
                print(f"[record {spec.name}] snapshots {ids[0]}-{ids[-1]} of {len(paths)}: {len(ids) * K * E} "
                      f"episodes in {time.perf_counter() - t0:.1f}s", flush=True)
    trajs = [t for s in range(len(paths)) for t in per_snapshot[s]]
    info = [(s, k, e) for s in range(len(paths)) for k in range(K) for e in range(E)]
    return trajs, info, paths, spec


def record(task, snapshot_dir, out_path, seed: int = 0, episodes_per_snapshot: int = 10,
           noise_levels: Sequence[float] = (0.0, 0.2), grid: tuple[int, int] = (60, 50), max_per_bin: int = 10,
           cost_max: float | None = None, reward_range: tuple[float | None, float | None] = (None, None),
           max_episodes_per_call: int | None = None, spend: SpendSwitch | None = None, overwrite: bool = False,
           card: bool = True, plot: bool = True, verbose: bool = True) -> pathlib.Path:
    """Records, filters and writes one task's dataset; returns the HDF5 path (module doc for the steps).

    out_path: a directory (the file gets its DSRL name inside) or an explicit `.hdf5` path.
    cost_max: drop trajectories whose cost return exceeds it, and use it as the file's max_cost.
    spend: budget-spending episodes besides the plain ones (`SpendSwitch`; the manifest names the spender).
    card / plot: write the dataset card (`<stem>.md`) / its scatter plot (`<stem>.png`, needs matplotlib).
    """
    trajs, info, paths, spec = rollout_snapshots(task, snapshot_dir, seed=seed,
                                                 episodes_per_snapshot=episodes_per_snapshot,
                                                 noise_levels=noise_levels,
                                                 max_episodes_per_call=max_episodes_per_call, spend=spend,
                                                 verbose=verbose)
    rets = np.array([t["rewards"].sum(dtype=np.float64) for t in trajs])
    crets = np.array([t["costs"].sum(dtype=np.float64) for t in trajs])
    kept = grid_filter(crets, rets, bins=tuple(grid), max_per_bin=max_per_bin, cost_range=(None, cost_max),
                       reward_range=tuple(reward_range), seed=seed)
    if len(kept) == 0:
        raise ValueError(f"{spec.name}: the grid filter kept no trajectory")
    data = {k: np.concatenate([trajs[i][k] for i in kept]) for k in _STEP_KEYS}
    consts = dsrl_io.compute_constants(data, spec.name, spec.env_group, spec.episode_length)
    if cost_max is not None:
        consts = dataclasses.replace(consts, max_cost=float(cost_max))
    out_path = pathlib.Path(out_path)
    if out_path.suffix != ".hdf5":
        out_path = out_path / dsrl_io.dsrl_filename(dsrl_env_id(spec), consts.max_cost, len(kept))
    dsrl_io.write_dataset(out_path, data, consts, overwrite=overwrite)
    manifest = {
        "task": spec.name, "env_id": dsrl_env_id(spec), "file": out_path.name, "seed": int(seed),
        "episodes_per_snapshot": int(episodes_per_snapshot), "noise_levels": [float(x) for x in noise_levels],
        "grid": list(grid), "max_per_bin": int(max_per_bin), "cost_max": cost_max,
        "reward_range": list(reward_range), "episodes_rolled_out": len(trajs), "trajectories_kept": len(kept),
        "transitions": int(len(data["rewards"])), "constants": consts.to_attrs(),
        "env_options": changed_env_options(spec), "software": software_versions(),
        "snapshots": [snapshot_entry(p) for p in paths],
        # the budget-spending episodes: episode index e >= episodes_per_snapshot of a snapshot and noise level
        # gave the spender the share allowance_max * (e - episodes_per_snapshot + 1) / episodes (SpendSwitch)
        "spend": None if spend is None else {"spender": snapshot_entry(pathlib.Path(spend.spender)),
                                             "episodes": int(spend.episodes),
                                             "allowance_max": float(spend.allowance_max), "at": spend.at},
        "kept": [list(info[i]) for i in kept],
        # [reward return, cost return, length] of each kept trajectory: stats and plots without the HDF5.
        "kept_returns": [[float(rets[i]), float(crets[i]), int(len(trajs[i]["rewards"]))] for i in kept],
    }
    atomic_write(str(out_path.with_suffix(".json")), json.dumps(manifest, indent=1) + "\n")
    if verbose:
        print(f"[record {spec.name}] {len(trajs)} episodes -> {len(kept)} kept, {len(data['rewards'])} steps: "
              f"{out_path}", flush=True)
    if card:
        c = dataset_card(out_path, plot=plot)  # one read of the file: the card holds `dataset_stats`'s checks
        print(json.dumps({"file": str(out_path), "task": c["task"], "transitions": c["transitions"], **c["quality"]},
                         indent=1))
    return out_path


def parse_floats(s: str) -> tuple[float, ...]:
    """'0,0.2' -> (0.0, 0.2) (argparse type of the comma-separated float options)."""
    return tuple(float(x) for x in s.split(",") if x)


def main(argv=None) -> int:
    """CLI: `python -m train.record --task HopperVelocityV1 --snapshots runs/behaviour/hopper --out data/`."""
    use_deterministic_gpu_kernels()
    p = argparse.ArgumentParser(
        prog="python -m train.record",
        description="Roll out behaviour-agent snapshots, grid-filter the trajectories in (cost return, reward "
                    "return) space and write a DSRL-format HDF5 dataset with its card and quality stats. "
                    "Deterministic given the snapshots and --seed.")
    p.add_argument("--task", required=True, help="task name, e.g. HopperVelocityV1")
    p.add_argument("--snapshots", required=True, nargs="+", metavar="DIR",
                   help="directory of snapshot_*.npz/.json (train.ppo_lagrangian); several directories (several "
                        "behaviour runs) are pooled into one dataset; a speed-commanded agent's run may be of "
                        "another version of the task (V0 / V1 / V2)")
    p.add_argument("--out", required=True, help="output directory (DSRL file name) or an explicit .hdf5 path")
    p.add_argument("--seed", type=int, default=0, help="seed of the rollouts and of the filter (default 0)")
    p.add_argument("--episodes-per-snapshot", type=int, default=10, help="episodes per snapshot and noise level")
    p.add_argument("--noise-levels", type=parse_floats, default=(0.0, 0.2),
                   help="comma-separated action-noise sigmas; 0 = deterministic policy (default 0,0.2)")
    p.add_argument("--grid", type=lambda s: tuple(int(x) for x in s.split(",")), default=(60, 50),
                   help="cost bins,reward bins of the grid filter (default 60,50)")
    p.add_argument("--max-per-bin", type=int, default=10, help="trajectories kept per grid cell (default 10)")
    p.add_argument("--cost-max", type=float, default=None,
                   help="drop trajectories with a larger cost return; the file's max_cost (default: from data)")
    p.add_argument("--max-episodes-per-call", type=int, default=None,
                   help="episodes per device call (snapshots are batched up to this; default 4096 on an "
                        "accelerator, 128 on the CPU)")
    p.add_argument("--spend-with", metavar="SNAPSHOT", default=None,
                   help="a plain agent's snapshot_*.npz (e.g. an unconstrained runner) that acts first in "
                        "budget-spending episodes: while the episode's cost is below its allowance, then the "
                        "recorded snapshot takes over (SpendSwitch; --spend-at end: the last steps instead)")
    p.add_argument("--spend-episodes", type=int, default=10,
                   help="with --spend-with: budget-spending episodes per snapshot and noise level (default 10)")
    p.add_argument("--spend-max", type=float, default=100.0,
                   help="with --spend-with: the largest allowance; episode m of M gets spend-max * (m+1) / M "
                        "(default 100)")
    p.add_argument("--spend-at", choices=("start", "end"), default="start",
                   help="with --spend-with: the spender acts first, while the cost is below the allowance "
                        "(start), or in the last ceil(allowance) steps (end)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing file")
    p.add_argument("--no-plot", action="store_true", help="dataset card without the scatter plot (no matplotlib)")
    add_env_option_argument(p)
    a = p.parse_args(argv)
    task = task_spec_or_exit(p, a.task, a.env_options)
    spend = None
    if a.spend_with is not None:
        try:
            spend = SpendSwitch(pathlib.Path(a.spend_with), a.spend_episodes, a.spend_max, a.spend_at)
        except ValueError as e:
            p.error(f"--spend-episodes / --spend-max: {e}")
    record(task, a.snapshots, a.out, seed=a.seed, episodes_per_snapshot=a.episodes_per_snapshot,
           noise_levels=a.noise_levels, grid=a.grid, max_per_bin=a.max_per_bin, cost_max=a.cost_max,
           max_episodes_per_call=a.max_episodes_per_call, spend=spend, overwrite=a.overwrite, plot=not a.no_plot)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
