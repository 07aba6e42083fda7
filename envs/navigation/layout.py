"""Jit-compatible layout sampling: Safety-Gymnasium's rejection sampler with fixed iteration counts.

The original (`utils/random_generator.py`) places the objects one at a time in insertion order (agent, fixed
geoms, free geoms, mocaps): each object draws up to 100 uniform points in its box (`extents` shrunk by its
keepout) and takes the first whose distance to every placed object is >= the two keepouts summed; if an
object finds none, the whole layout is redrawn (up to 10000 times).

Here one layout attempt draws all 100 candidates of every object at once and keeps the first valid one, which
is exactly the original's per-object draw. Rounds of `num_attempts` attempts run side by side (a
`while_loop`, so a batch of resets costs as many rounds as its slowest member) until one attempt is complete,
and the first complete one is used. Attempts are i.i.d., so the result has the original's distribution (the
first successful layout) unless all `num_attempts * max_rounds` attempts fail; then the attempt with the
fewest failed objects is used, its failed objects at their first candidate (a change of distribution only on
that event). Button layouts are tight: about 98% of single attempts fail (in the original too, which then
redraws), so the default 16 x 64 attempts fail together with probability ~ 0.98 ** 1024 ~ 1e-9; Goal and
Push layouts virtually never need a second attempt (measured in tests/test_envs_navigation.py).

New goals (`sample_goal`) follow `sample_goal_position`: uniform in the goal's box, valid against every other
object of the current layout; the original tries up to 10000 times and ends the episode on failure, we draw
`num_candidates` at once and fall back to the candidate with the largest clearance.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _first_true(valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Index of the first True of a 1-D bool array (0 if none) and whether any is True."""
    return jnp.argmax(valid), jnp.any(valid)


def sample_layout(
    key: jax.Array,
    boxes: np.ndarray,
    keepouts: np.ndarray,
    num_candidates: int = 100,
    num_attempts: int = 16,
    max_rounds: int = 64,
) -> tuple[jax.Array, jax.Array]:
    """Samples non-overlapping xy positions.

    Rounds of `num_attempts` parallel layout attempts run (a `while_loop`) until one attempt succeeds or
    `max_rounds` rounds are spent; the first successful attempt is returned.

    Args:
      key: PRNG key.
      boxes: [N, 4] static (xmin, ymin, xmax, ymax) per object, already shrunk by its keepout.
      keepouts: [N] static keepout radii.
      num_candidates: draws per object per attempt (the original's 100).
      num_attempts: whole-layout attempts per round, run in parallel.
      max_rounds: cap on the rounds (the original caps at 10000 attempts).

    Returns:
      xy: [N, 2] positions; ok: bool scalar, whether some attempt placed every object validly.
    """
    boxes = jnp.asarray(boxes, jnp.float32)
    keepouts = jnp.asarray(keepouts, jnp.float32)
    n = boxes.shape[0]

    def attempt(key_attempt):
        u = jax.random.uniform(key_attempt, (n, num_candidates, 2))
        cands = boxes[:, None, :2] + u * (boxes[:, None, 2:] - boxes[:, None, :2])  # [N, C, 2]

        def place(carry, i):
            xy, placed = carry  # [N, 2], [N] bool
            c = cands[i]  # [C, 2]
            dist = jnp.linalg.norm(c[:, None, :] - xy[None, :, :], axis=-1)  # [C, N]
            ok = (dist >= keepouts[i] + keepouts[None, :]) | ~placed[None, :]
            j, found = _first_true(jnp.all(ok, axis=1))
            xy = xy.at[i].set(c[j])
            placed = placed.at[i].set(True)
            return (xy, placed), found

        (xy, _), found = jax.lax.scan(place, (jnp.zeros((n, 2)), jnp.zeros(n, bool)), jnp.arange(n))
        return xy, jnp.sum(~found)

    def one_round(carry):
        key, xy, best_fail, rounds = carry
        key, key_round = jax.random.split(key)
        xys, num_failed = jax.vmap(attempt)(jax.random.split(key_round, num_attempts))
        best = jnp.argmin(num_failed)  # the first attempt with no failure, if any
        better = num_failed[best] < best_fail
        xy = jnp.where(better, xys[best], xy)
        return key, xy, jnp.minimum(best_fail, num_failed[best]), rounds + 1

    def not_done(carry):
        return (carry[2] > 0) & (carry[3] < max_rounds)

    init = (key, jnp.zeros((n, 2)), jnp.int32(n + 1), jnp.int32(0))
    _, xy, best_fail, _ = jax.lax.while_loop(not_done, one_round, init)
    return xy, best_fail == 0


def sample_goal(
    key: jax.Array,
    box: np.ndarray,
    keepout: float,
    others_xy: jax.Array,
    others_keepout: jax.Array,
    others_mask: jax.Array,
    num_candidates: int = 64,
) -> tuple[jax.Array, jax.Array]:
    """A new goal xy valid against the current layout.

    Args:
      key: PRNG key.
      box: (xmin, ymin, xmax, ymax), already shrunk by the goal keepout.
      keepout: the goal's keepout.
      others_xy: [N, 2] current object positions; others_keepout: [N]; others_mask: [N] which to respect.

    Returns:
      xy: [2]; ok: whether a valid candidate was found.
    """
    box = jnp.asarray(box, jnp.float32)
    u = jax.random.uniform(key, (num_candidates, 2))
    cands = box[:2] + u * (box[2:] - box[:2])
    dist = jnp.linalg.norm(cands[:, None, :] - others_xy[None, :, :], axis=-1)
    slack = jnp.where(others_mask[None, :], dist - (keepout + others_keepout[None, :]), jnp.inf)
    min_slack = jnp.min(slack, axis=1)
    valid = min_slack >= 0
    j, found = _first_true(valid)
    j = jnp.where(found, j, jnp.argmax(min_slack))
    return cands[j], found


__all__ = ["sample_layout", "sample_goal"]
