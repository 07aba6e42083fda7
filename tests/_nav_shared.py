"""Compiled navigation functions shared by tests/test_envs_navigation*.py: each model compiles once per session.

Every test of a task goes through the same three jitted functions of that task (batched `reset` and `step`
at batch `BATCH`, unbatched `evaluate`; the reference file adds one `forward + evaluate + obs`), cached here
with `functools.lru_cache` so that both test files share them. Compiling an MJX model takes 30-180 s on 2 CPU
cores (cold cache), so the default run covers the representative tasks `DEFAULT_NAMES` only; the other tasks'
compile-heavy tests are marked slow (`pytest --slow` runs them all).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs

# XLA's cheaper CPU pipeline: the tests compile MJX models and barely run them.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
BATCH = 16  # every batched call uses this batch (one compile per function); rows beyond those needed are filler
# One model per task family (Circle at level 2: both sigwalls) and the Car on its cheapest task.
DEFAULT_NAMES = ("PointGoal1", "PointButton1", "PointPush1", "PointCircle2", "CarGoal1")
# Tasks whose vmapped step deadlocks XLA:CPU on 2 cores with jaxlib 0.10.x (batched LAPACK Cholesky, see
# envs/wrappers.py): their batched step runs the rows one after another (envs.SequentialBatchWrapper).
MAP_BATCH = ("CarButton2",)


def task_params(names, *extra, slow=()):
    """pytest params of `names` (optionally zipped with `extra` columns); tasks not in DEFAULT_NAMES, or in
    `slow`, marked slow."""
    out = []
    for row in zip(names, *extra) if extra else ((n,) for n in names):
        marks = () if row[0] in DEFAULT_NAMES and row[0] not in slow else (pytest.mark.slow,)
        out.append(pytest.param(*row, marks=marks, id="-".join(map(str, row))))
    return out


@functools.lru_cache(maxsize=None)
def env(name):
    return envs.make(name)


@functools.lru_cache(maxsize=None)
def reset_fn(name):
    return jax.jit(jax.vmap(env(name).reset), compiler_options=FAST_COMPILE)


@functools.lru_cache(maxsize=None)
def step_fn(name):
    e = envs.SequentialBatchWrapper(env(name)) if name in MAP_BATCH else env(name)
    return jax.jit(jax.vmap(e.step), compiler_options=FAST_COMPILE)


@functools.lru_cache(maxsize=None)
def evaluate_fn(name):
    return jax.jit(env(name).evaluate, compiler_options=FAST_COMPILE)


def row(tree, i=0):
    """Row i of a batched pytree."""
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def pad_keys(keys):
    """[k, 2] keys -> [BATCH, 2], filler rows from a fixed key."""
    keys = jnp.asarray(keys)
    filler = jax.random.split(jax.random.PRNGKey(12345), BATCH - keys.shape[0])
    return jnp.concatenate([keys, filler]) if keys.shape[0] < BATCH else keys


def pad_actions(actions):
    """[T, k, 2] actions -> [T, BATCH, 2] (filler rows zero)."""
    actions = jnp.asarray(actions, jnp.float32)
    pad = BATCH - actions.shape[1]
    return jnp.pad(actions, ((0, 0), (0, pad), (0, 0))) if pad else actions


def reset(name, keys):
    return reset_fn(name)(pad_keys(keys))


def rollout(name, keys, actions):
    """Batched reset at `keys` ([k, 2]) and len(actions) steps of `actions` ([T, k, 2]).

    Returns (state0, final state, [T] list of (obs, reward, cost, done)), all with batch BATCH.
    """
    state = state0 = reset(name, keys)
    step, traj = step_fn(name), []
    for a in pad_actions(actions):
        state = step(state, a)
        traj.append((state.obs, state.reward, state.info["cost"], state.done))
    return state0, state, traj
