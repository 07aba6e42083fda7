"""Small deterministic DSRL-shaped datasets for tests and demos (no simulator needed).

Tasks of one environment share the dynamics (seeded by the environment name), tasks differ in their cost
function (seeded by the task name), like PointButton1 / PointButton2 sharing (S, A, P):

    s' = 0.9 s + 0.3 tanh(a B) + noise                        (B [act_dim, obs_dim], per environment)
    r  = reward_unit * max(0, 0.5 + 0.5 a.u + 0.2 tanh(s.w))  (u, w per environment)
    c  = 1[s.v + 0.5 a.u > threshold]                          (v, threshold per task; v leans along u B)

The behaviour policy a = clip(alpha u + 0.4 tanh(s K) + 0.3 noise, -1, 1) has a per-trajectory
aggressiveness alpha ~ U(-0.5, 1), so the data sweeps a reward-cost frontier as DSRL's does (high-reward
actions push the state into the hazard). Episodes stop at a terminal (probability `terminal_prob` per step)
or at the time limit (timeout).
"""

from __future__ import annotations

import zlib

import jax
import numpy as np

from copdt_jax.dsrl_io import TaskConstants, compute_constants


def _rng(*parts) -> np.random.Generator:
    return np.random.default_rng([zlib.crc32(str(p).encode()) for p in parts])


def _unit(x):
    return x / max(float(np.linalg.norm(x)), 1e-8)


def _seed_int(seed) -> int:
    if isinstance(seed, (int, np.integer)):
        return int(seed)
    key = seed if not jax.dtypes.issubdtype(getattr(seed, "dtype", None), jax.dtypes.prng_key) \
        else jax.random.key_data(seed)
    return int(np.asarray(key, np.uint64).ravel().sum() % (2**32))


def synthetic_dataset(seed, constants: TaskConstants, n_traj: int, *, terminal_prob: float | None = None,
                      reward_unit: float = 1.0, noise: float = 0.05) -> dict[str, np.ndarray]:
    """DSRL-format arrays (`dsrl_io.KEYS`) of `n_traj` trajectories; only the task name, env_group,
    obs_dim, act_dim and episode_length of `constants` are used (use `compute_constants` or
    `synthetic_task` for constants matching the data).

    Args:
      seed: int or JAX PRNG key; the same seed gives the same arrays.
      terminal_prob: per-step chance of a terminal (default 0.5 / episode_length, ~40% of episodes end early).
    Returns:
      dict with observations / next_observations [N, obs_dim], actions [N, act_dim], rewards / costs [N]
      float32 (costs 0/1), terminals / timeouts [N] bool.
    """
    d, a_dim, horizon = constants.obs_dim, constants.act_dim, constants.episode_length
    p_term = 0.5 / horizon if terminal_prob is None else terminal_prob
    env = _rng("env", constants.env_group, d, a_dim)
    b = env.normal(size=(a_dim, d)) / np.sqrt(a_dim)
    u = _unit(env.normal(size=a_dim))
    w = _unit(env.normal(size=d))
    k_pol = env.normal(size=(d, a_dim)) * 0.3
    task_rng = _rng("task", constants.task)
    v = _unit(0.7 * _unit(u @ b) + 0.3 * _unit(task_rng.normal(size=d)))
    threshold = task_rng.uniform(0.6, 1.4)

    rng = np.random.default_rng(_seed_int(seed))
    alpha = rng.uniform(-0.5, 1.0, size=(n_traj, 1))
    s = rng.normal(scale=0.3, size=(n_traj, d))
    obs, act, nxt, rew, cost = [], [], [], [], []
    for _ in range(horizon):
        a = np.clip(alpha * u + 0.4 * np.tanh(s @ k_pol) + 0.3 * rng.normal(size=(n_traj, a_dim)), -1.0, 1.0)
        s2 = 0.9 * s + 0.3 * np.tanh(a @ b) + noise * rng.normal(size=s.shape)
        r = reward_unit * np.maximum(0.0, 0.5 + 0.5 * (a @ u) + 0.2 * np.tanh(s @ w))
        c = (s @ v + 0.5 * (a @ u) > threshold).astype(np.float32)
        obs.append(s), act.append(a), nxt.append(s2), rew.append(r), cost.append(c)
        s = s2
    term = rng.uniform(size=(horizon, n_traj)) < p_term
    length = np.where(term.any(0), term.argmax(0) + 1, horizon)  # [n_traj]
    t_idx = np.arange(horizon)[:, None]
    keep = (t_idx < length).T  # [n_traj, horizon]
    stack = lambda xs: np.stack(xs, 1)[keep]  # trajectory-major flattening
    terminals = ((t_idx == length - 1) & term.any(0)).T[keep]
    timeouts = ((t_idx == length - 1) & ~term.any(0)).T[keep]
    return {"observations": stack(obs).astype(np.float32), "next_observations": stack(nxt).astype(np.float32),
            "actions": stack(act).astype(np.float32), "rewards": stack(rew).astype(np.float32),
            "costs": stack(cost).astype(np.float32), "terminals": terminals, "timeouts": timeouts}


def synthetic_task(seed, task: str, env_group: str, obs_dim: int, act_dim: int, episode_length: int,
                   n_traj: int, **kwargs) -> tuple[TaskConstants, dict[str, np.ndarray]]:
    """(constants computed from the data, data) of one synthetic task, ready for `dataset.build_bank`."""
    shape_only = TaskConstants(task, env_group, obs_dim, act_dim, episode_length, 0.0, 0.0, 0.0)
    data = synthetic_dataset(seed, shape_only, n_traj, **kwargs)
    return compute_constants(data, task, env_group, episode_length), data
