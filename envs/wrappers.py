"""Brax-style wrappers of the MJX tasks.

`SequentialBatchWrapper` makes a task's `reset` and `step` run one batch row after another when they are
vmapped (`jax.custom_batching.sequential_vmap`: a `lax.map` over the rows), while everything around them
(a policy, the episode bookkeeping) stays vmapped. Outside vmap it changes nothing.

Why: on CPU with jaxlib 0.10.x, a vmapped MJX step can deadlock XLA:CPU on machines with few cores. MJX's
Newton solver factors its Hessian with `jax.scipy.linalg.cho_factor`; batched, that is LAPACK `potrf`
through jaxlib's `ParallelBatchMap`, which hands the batch to the intra-op thread pool and blocks the
calling pool thread until it is done. When every pool thread is such a waiter nothing runs. We saw it on a
2-core machine with CarButton2 (every `tf_XLAEigen` worker in `BlockingCounter::Wait` under
`CholeskyFactorization`). Unbatched factorisations run inline, so the wrapped task gives the same numbers and
cannot wedge; it is slower on CPU (no vectorisation across rows), and on a GPU there is no reason to use it.
"""

from __future__ import annotations

import jax
from brax.envs.base import Env, State, Wrapper


class SequentialBatchWrapper(Wrapper):
    """`reset` / `step` of `env`, run row by row under vmap (see the module docstring)."""

    def __init__(self, env: Env):
        super().__init__(env)
        self._reset = jax.custom_batching.sequential_vmap(env.reset)
        self._step = jax.custom_batching.sequential_vmap(env.step)

    def reset(self, rng: jax.Array) -> State:
        return self._reset(rng)

    def step(self, state: State, action: jax.Array) -> State:
        return self._step(state, action)
