"""Time loops that stop early: `lax.scan` semantics, run in chunks inside a `lax.while_loop`.

Episode roll-outs of terminating tasks (Hopper, Walker2d, Ant fall over; most episodes of an untrained
policy end within a few dozen steps) waste most of a fixed-length `lax.scan` over the time limit.
`scan_while` runs the same step function in chunks of `chunk` steps and stops after the chunk in which
`alive(carry)` became False. Under `jax.vmap` the loop runs until every element of the batch has stopped
(the finished ones are held by select), so a batch costs as much as its longest episode.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp


def chunk_length(num_steps: int, target: int) -> int:
    """The largest divisor of num_steps that is <= target, so that chunks tile the steps exactly."""
    if num_steps < 1 or target < 1:
        raise ValueError(f"num_steps and target must be >= 1, got {num_steps}, {target}")
    return max(d for d in range(1, min(target, num_steps) + 1) if num_steps % d == 0)


def scan_while(step: Callable[[Any, Any], tuple[Any, Any]], carry, xs, alive: Callable[[Any], jax.Array],
               chunk: int = 50):
    """`lax.scan(step, carry, xs)` that stops once `alive(carry)` is False at the end of a chunk.

    xs: pytree with leading axis T (the steps); chunks have length `chunk_length(T, chunk)`. Returns
    (carry, ys) like `lax.scan`, with ys of leading axis T; the entries of steps that did not run are
    zeros. Steps that run see exactly the carry and xs[t] that `lax.scan` would give them, so every step
    up to the stop equals the scan's (the stop is decided between chunks, never inside one).
    """
    num_steps = jax.tree.leaves(xs)[0].shape[0]
    size = chunk_length(num_steps, chunk)
    x0 = jax.tree.map(lambda x: x[0], xs)
    y_shapes = jax.eval_shape(lambda c, x: step(c, x)[1], carry, x0)
    ys = jax.tree.map(lambda s: jnp.zeros((num_steps,) + s.shape, s.dtype), y_shapes)

    def body(state):
        i, carry, ys = state
        t0 = i * size
        chunk_xs = jax.tree.map(lambda x: jax.lax.dynamic_slice_in_dim(x, t0, size), xs)
        carry, chunk_ys = jax.lax.scan(step, carry, chunk_xs)
        ys = jax.tree.map(lambda b, y: jax.lax.dynamic_update_slice_in_dim(b, y, t0, 0), ys, chunk_ys)
        return i + 1, carry, ys

    def cond(state):
        i, carry, _ = state
        return (i < num_steps // size) & alive(carry)

    _, carry, ys = jax.lax.while_loop(cond, body, (jnp.int32(0), carry, ys))
    return carry, ys


__all__ = ["chunk_length", "scan_while"]
