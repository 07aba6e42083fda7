"""Shared pytrees and aliases. Every batch is a `flax.struct.dataclass` of arrays.

Multi-task layout: M tasks grouped into E environments (tasks sharing S, A, P). Observations and actions
of every environment are zero-padded to the widest environment (`obs_dim`, `act_dim` below are those
maxima); `obs_mask[e]` / `act_mask[e]` say which columns are real for environment e. Batches drawn for
Algorithm 1 are grouped by task on the leading axis: [M, B, ...] (or by environment: [E, B, ...]).
"""

from __future__ import annotations

from typing import Any, Mapping

import jax
from flax import struct

PRNGKey = jax.Array
Params = Any
Metrics = Mapping[str, jax.Array]


@struct.dataclass
class Transitions:
    """(s, a, s', r, c) tuples. Shapes: obs/next_obs [..., obs_dim], actions [..., act_dim], rest [...]."""

    obs: jax.Array
    actions: jax.Array
    next_obs: jax.Array
    rewards: jax.Array
    costs: jax.Array


@struct.dataclass
class Windows:
    """K-step trajectory windows, right-padded as OSRL (`mask` 1 on real steps, 0 on padding).

    Shapes: obs [..., K, obs_dim], actions [..., K, act_dim], rewards/costs/rtg/ctg [..., K] (float32),
    timesteps [..., K] (int32, step index within the episode), mask [..., K] (float32).
    rtg / ctg are the un-scaled reward-to-go and cost-to-go at each step (including that step).
    """

    obs: jax.Array
    actions: jax.Array
    rewards: jax.Array
    costs: jax.Array
    rtg: jax.Array
    ctg: jax.Array
    timesteps: jax.Array
    mask: jax.Array


@struct.dataclass
class Prompts:
    """Prompt trajectories tau* (Eq. 5): obs [..., L, obs_dim], actions [..., L, act_dim],
    rewards/costs/mask [..., L]. Padded steps have mask 0 and are left out of the mean of Eq. 5."""

    obs: jax.Array
    actions: jax.Array
    rewards: jax.Array
    costs: jax.Array
    mask: jax.Array


@struct.dataclass
class TaskBatch:
    """One multi-task update batch (Algorithm 1): every task contributes B samples.

    task [M] (int32 task index), env [M] (int32 environment index of each task),
    reward_scale [M] (multiplier applied to RTG tokens of that task), plus the per-stage payload,
    each leaf with leading axes [M, B] (prompts: [M, B, L, ...] or [M, P, L, ...]). Once p_e is frozen
    (CPRTG + DT stage) the prompt encodings of all trajectories are computed once and batches carry `z`.
    """

    task: jax.Array
    env: jax.Array
    reward_scale: jax.Array
    transitions: Transitions | None = None
    windows: Windows | None = None
    prompts: Prompts | None = None
    z: jax.Array | None = None  # precomputed prompt encodings [M, B, z_dim] (p_e frozen); overrides prompts
