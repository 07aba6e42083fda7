"""envs.SequentialBatchWrapper: under vmap the wrapped step runs row by row (its LAPACK Cholesky is unbatched,
the point of the wrapper) and gives the vmapped step's numbers."""

import re

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State

import envs
from tests._toy_env import ToyCostEnv


class CholeskyEnv(Env):
    """A toy env whose step factors a 3x3 SPD matrix built from the state, as MJX's Newton solver does."""

    observation_size, action_size, backend = 3, 3, "toy"

    def reset(self, rng):
        x = jax.random.normal(rng, (3,))
        return State(None, x, jnp.zeros(()), jnp.zeros(()), {}, {"cost": jnp.zeros(())})

    def step(self, state, action):
        v = state.obs + action
        h = jnp.eye(3) * 2.0 + jnp.outer(v, v)
        c, _ = jax.scipy.linalg.cho_factor(h)
        obs = jax.scipy.linalg.cho_solve((c, False), v)
        return state.replace(obs=obs, reward=jnp.sum(c), info={"cost": (obs[0] > 0).astype(jnp.float32)})


def _potrf_batch_dims(env, states, actions) -> set[str]:
    """num_batch_dims of every LAPACK potrf call in the lowered vmapped step (CPU)."""
    text = jax.jit(jax.vmap(env.step)).lower(states, actions).as_text()
    return set(re.findall(r'lapack_spotrf_ffi\([^\n]*?num_batch_dims = "(\d+)"', text))


def test_sequential_batch_same_numbers_and_unbatched_cholesky():
    env, wrapped = CholeskyEnv(), envs.SequentialBatchWrapper(CholeskyEnv())
    keys = jax.random.split(jax.random.PRNGKey(0), 5)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (5, 3), minval=-1, maxval=1)
    s_vmap, s_seq = jax.vmap(env.reset)(keys), jax.vmap(wrapped.reset)(keys)
    out_vmap, out_seq = jax.vmap(env.step)(s_vmap, actions), jax.vmap(wrapped.step)(s_seq, actions)
    for a, b in zip(jax.tree.leaves(out_vmap), jax.tree.leaves(out_seq)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # Unbatched: row i equals the unwrapped step of row i alone.
    row = jax.tree.map(lambda x: x[2], s_vmap)
    np.testing.assert_allclose(jax.jit(wrapped.step)(row, actions[2]).obs, out_seq.obs[2], rtol=1e-5, atol=1e-6)
    if jax.default_backend() == "cpu":  # the factorisation the deadlock comes from: batched vs one matrix
        assert _potrf_batch_dims(env, s_vmap, actions) == {"1"}
        assert _potrf_batch_dims(wrapped, s_seq, actions) == {"0"}


def test_sequential_batch_keeps_brax_api():
    wrapped = envs.SequentialBatchWrapper(ToyCostEnv())
    assert (wrapped.observation_size, wrapped.action_size, wrapped.unwrapped.backend) == (2, 2, "toy")
    keys = jax.random.split(jax.random.PRNGKey(2), 4)
    state = jax.vmap(wrapped.reset)(keys)
    state = jax.vmap(wrapped.step)(state, jnp.full((4, 2), 0.7))
    np.testing.assert_array_equal(state.info["cost"], np.ones(4))  # a0 = 0.7 > 0.5 costs
