"""One jitted rollout that vmaps many episodes of a policy on an MJX task.

A policy is a pair of pure functions (the CoPDT deployment step fits, see `copdt_jax.policy`):
    init(params, episode_input, key) -> policy_state          # once per episode (e.g. prompt encoding)
    act(params, policy_state, obs, last_cost, key) -> (action, policy_state)
`episode_input` is a pytree of per-episode data (budget, task id, prompt, ...) with a leading episode axis.

Correctness rules (users of other tools have been bitten here):
  * every episode starts from its own fresh random initial state (its own reset key);
  * returns, costs and lengths stop accumulating at the episode's first `done` (termination) or at the
    time limit; nothing after the first done counts (the env is stepped on, masked, to the end of the
    current chunk of steps; the loop stops once every episode of the batch has ended: `copdt_jax.loops`);
  * `last_cost` handed to `act` is the previous step's cost (0 at the first step), so a CTG is updated as
    C_{t+1} = C_t - c_t.

Devices: given a `mesh` (`copdt_jax.sharding.make_mesh`), the episode axis is split over its "data" axis
(each device runs its share of the episodes; params replicated) and the results come back replicated;
`run_in_chunks` pads every chunk to a multiple of the device count. Episodes are independent and keyed
individually, so the returns equal those of the unsharded rollout (mesh=None, plain jit).
"""

from __future__ import annotations

import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from copdt_jax import loops, sharding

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
        carry, _ = loops.scan_while(step, carry, jax.random.split(key_steps, episode_length),
                                    alive=lambda c: c[4] > 0)
        ret, cost, length = carry[-3:]
        return EpisodeStats(reward_return=ret, cost_return=cost, length=length.astype(jnp.int32))

    return episode


def make_batched_rollout(env, init: PolicyInit, act: PolicyAct, episode_length: int, pass_reward: bool = False,
                         mesh=None):
    """Jitted `rollout(params, episode_inputs, keys) -> EpisodeStats [N]`, episodes vmapped.

    mesh: split the N episodes over the mesh's "data" axis. N must divide by its device count and the
    arguments must be placed as `run_in_chunks` places them: params `sharding.replicate`d, episode inputs
    and keys `sharding.shard_leading`. The stats come back replicated. None: a plain single-device jit.
    """
    episode = jax.vmap(make_episode_fn(env, init, act, episode_length, pass_reward), in_axes=(None, 0, 0))
    if mesh is None:
        return jax.jit(episode)
    rep, split = sharding.replicated(mesh), sharding.data_sharded(mesh)
    return jax.jit(episode, in_shardings=(rep, split, split), out_shardings=rep)


def chunk_size(n: int, max_parallel: int, num_devices: int = 1) -> int:
    """Episodes per rollout call: min(n, max_parallel), made a multiple of `num_devices` (rounded up when
    that stays within max_parallel, else down; at least one episode per device)."""
    if max_parallel <= 0:
        raise ValueError(f"max_parallel must be positive, got {max_parallel}")
    chunk = min(n, max_parallel)
    if chunk % num_devices:
        up = -(-chunk // num_devices) * num_devices
        chunk = up if up <= max_parallel else max((max_parallel // num_devices) * num_devices, num_devices)
    return chunk


def run_in_chunks(rollout, params, episode_inputs, keys: jax.Array, max_parallel: int, mesh=None) -> EpisodeStats:
    """Runs `rollout` over N episodes at most `max_parallel` at a time (memory bound).

    The last chunk is padded to the chunk size (repeating its first episode) so that every call has the
    same shapes and the rollout compiles once; the padding is dropped from the result. With a `mesh` (the
    one `rollout` was made for) the chunk is a multiple of its device count (see `chunk_size`) and the
    episodes of a chunk are split over the devices.
    """
    n = int(keys.shape[0])
    chunk = chunk_size(n, max_parallel, 1 if mesh is None else sharding.device_count(mesh))
    if mesh is not None:
        params = sharding.replicate(params, mesh)
    outs = []
    for i in range(math.ceil(n / chunk)):
        idx = np.arange(i * chunk, min((i + 1) * chunk, n))
        pad = chunk - len(idx)
        idx = np.concatenate([idx, np.full(pad, idx[0])]) if pad else idx
        sub_inputs, sub_keys = jax.tree.map(lambda x: x[idx], episode_inputs), keys[idx]
        if mesh is not None:
            sub_inputs, sub_keys = sharding.shard_leading((sub_inputs, sub_keys), mesh)
        stats = rollout(params, sub_inputs, sub_keys)
        outs.append(jax.tree.map(lambda x: np.asarray(x)[: chunk - pad], stats))
    return jax.tree.map(lambda *xs: np.concatenate(xs), *outs)
