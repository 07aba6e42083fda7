"""copdt_jax.loops.scan_while: lax.scan semantics in chunks, stopping early (hand-computed values)."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from copdt_jax.loops import chunk_length, scan_while


def test_chunk_length_is_the_largest_divisor_not_above_the_target():
    assert [chunk_length(1000, 50), chunk_length(500, 50), chunk_length(12, 5), chunk_length(7, 5),
            chunk_length(3, 50)] == [50, 50, 4, 1, 3]
    with pytest.raises(ValueError, match="num_steps"):
        chunk_length(0, 50)


def _step(carry, x):
    """Running sum of x until it exceeds `limit` (then alive = False); y = (sum so far, step ran)."""
    total, alive, limit = carry
    total = total + x
    return (total, alive & (total <= limit), limit), (total, jnp.ones((), bool))


@pytest.mark.parametrize("chunk", [1, 3, 4, 12])
def test_scan_while_equals_scan_until_the_stop_and_stops_after_the_chunk(chunk):
    xs = jnp.arange(1.0, 13.0)  # sums 1, 3, 6, 10, 15, ...: exceeds 9 at step 3 (0-based)
    carry0 = (jnp.float32(0), jnp.array(True), jnp.float32(9))
    (total, alive, _), (sums, ran) = jax.jit(lambda c, x: scan_while(_step, c, x, lambda c: c[1], chunk))(carry0, xs)
    _, (ref_sums, _) = jax.lax.scan(_step, carry0, xs)
    size = chunk_length(12, chunk)
    steps_run = -(-4 // size) * size  # the stop is decided at the end of the chunk holding step 3
    chex.assert_shape(sums, (12,))
    np.testing.assert_array_equal(ran, np.arange(12) < steps_run)
    np.testing.assert_array_equal(sums[:steps_run], ref_sums[:steps_run])
    assert not sums[steps_run:].any() and total == ref_sums[steps_run - 1] and not alive


def test_scan_while_under_vmap_runs_until_the_last_element_stops():
    xs = jnp.ones((2, 12))
    carry0 = (jnp.zeros(2), jnp.ones(2, bool), jnp.array([2.0, 6.0]))  # stop after step 2 and step 6
    fn = jax.vmap(lambda c, x: scan_while(_step, c, x, lambda c: c[1], chunk=4))
    (total, alive, _), (sums, ran) = jax.jit(fn)(carry0, xs)
    np.testing.assert_array_equal(ran.sum(1), [4, 8])  # each element keeps its own carry after its stop
    np.testing.assert_array_equal(total, [4.0, 8.0])
    np.testing.assert_array_equal(sums[1, :8], np.arange(1.0, 9.0))
    assert not alive.any()
