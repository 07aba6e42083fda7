"""One jitted rollout that vmaps many episodes of a policy on an MJX task.

A policy is a pair of pure functions (the CoPDT deployment step fits, see `copdt_jax.policy`):
    init(params, episode_input, key) -> policy_state          # once per episode (e.g. prompt encoding)
    act(params, policy_state, obs, last_cost, key) -> (action, policy_state)
`episode_input` is a pytree of per-episode data (budget, task id, prompt, ...) with a leading episode axis.

Correctness rules (users of other tools have been bitten here):
  * every episode starts from its own fresh random initial state (its own reset key);
  * returns, costs and lengths stop accumulating at the episode's first `done` (termination) or at the
    time limit; nothing after the first done counts (the env is stepped on, but masked);
  * `last_cost` handed to `act` is the previous step's cost (0 at the first step), so a CTG is updated as
    C_{t+1} = C_t - c_t.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

PolicyInit = Callable[[Any, Any, jax.Array], Any]
PolicyAct = Callable[[Any, Any, jax.Array, jax.Array, jax.Array], tuple[jax.Array, Any]]


@struct.dataclass
class EpisodeStats:
    """Per-episode results, each [N]: reward return, cost return, length (steps until the first done)."""

    reward_return: jax.Array
    cost_return: jax.Array
    length: jax.Array


def make_episode_fn(env, init: PolicyInit, act: PolicyAct, episode_length: int, pass_reward: bool = False):
    """`episode(params, episode_input, key) -> EpisodeStats` for ONE episode (scalars); vmap it.

    pass_reward: also hand the previous reward to `act` as `last_reward=` (policies with a hand-set RTG).
    """

    def episode(params, episode_input, key):
        key_reset, key_init, key_steps = jax.random.split(key, 3)
        env_state = env.reset(key_reset)
        policy_state = init(params, episode_input, key_init)
        zero = jnp.zeros((), jnp.float32)

        def step(carry, key_t):
            env_state, policy_state, last_cost, last_reward, alive, ret, cost, length = carry
            extra = {"last_reward": last_reward} if pass_reward else {}
            action, policy_state = act(params, policy_state, env_state.obs, last_cost, key_t, **extra)
            env_state = env.step(env_state, action)
            r = env_state.reward.astype(jnp.float32)
            c = env_state.info["cost"].astype(jnp.float32)
            ret = ret + alive * r
            cost = cost + alive * c
            length = length + alive
            alive = alive * (1.0 - env_state.done.astype(jnp.float32))
            return (env_state, policy_state, c, r, alive, ret, cost, length), None

        carry = (env_state, policy_state, zero, zero, jnp.ones((), jnp.float32), zero, zero, zero)
        carry, _ = jax.lax.scan(step, carry, jax.random.split(key_steps, episode_length))
        ret, cost, length = carry[-3:]
        return EpisodeStats(reward_return=ret, cost_return=cost, length=length.astype(jnp.int32))

    return episode


def make_batched_rollout(env, init: PolicyInit, act: PolicyAct, episode_length: int, pass_reward: bool = False):
    """Jitted `rollout(params, episode_inputs, keys) -> EpisodeStats [N]`, episodes vmapped."""
    episode = make_episode_fn(env, init, act, episode_length, pass_reward)
    return jax.jit(jax.vmap(episode, in_axes=(None, 0, 0)))


def run_in_chunks(rollout, params, episode_inputs, keys: jax.Array, max_parallel: int) -> EpisodeStats:
    """Runs `rollout` over N episodes at most `max_parallel` at a time (memory bound).

    The last chunk is padded to the chunk size (repeating its first episode) so that every call has the
    same shapes and the rollout compiles once; the padding is dropped from the result.
    """
    n = int(keys.shape[0])
    if max_parallel <= 0:
        raise ValueError(f"max_parallel must be positive, got {max_parallel}")
    chunk = min(n, max_parallel)
    outs = []
    for i in range(math.ceil(n / chunk)):
        idx = np.arange(i * chunk, min((i + 1) * chunk, n))
        pad = chunk - len(idx)
        idx = np.concatenate([idx, np.full(pad, idx[0])]) if pad else idx
        sub_inputs = jax.tree.map(lambda x: x[idx], episode_inputs)
        stats = rollout(params, sub_inputs, keys[idx])
        outs.append(jax.tree.map(lambda x: np.asarray(x)[: chunk - pad], stats))
    return jax.tree.map(lambda *xs: np.concatenate(xs), *outs)
