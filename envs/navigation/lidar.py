"""Safety-Gymnasium's pseudo-lidar (`BaseTask._obs_lidar_pseudo`, alias on), vectorised over all objects.

For an object at p: ego = ((p_x, p_y, 0) - agent_xpos) @ agent_xmat, keep (x, y); d = |ego|;
theta = atan2(y, x) mod 2pi; s = 2pi / num_bins; b = floor(theta / s); r = max(0, max_dist - d) / max_dist;
bin b takes r, bin b+1 takes alpha * r and bin b-1 takes (1 - alpha) * r with alpha = (theta - b s) / s; each
bin keeps the maximum over the objects of its type.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def pseudo_lidar(
    positions: jax.Array,
    group: np.ndarray,
    num_groups: int,
    agent_xpos: jax.Array,
    agent_xmat: jax.Array,
    num_bins: int = 16,
    max_dist: float = 3.0,
    mask: jax.Array | None = None,
) -> jax.Array:
    """Lidar readings of several object types at once.

    Args:
      positions: [M, 2] (or [M, 3], z ignored) object positions in the world frame.
      group: [M] static object type index of each position, in 0..num_groups-1.
      num_groups: number of object types.
      agent_xpos: [3] agent body position; agent_xmat: [3, 3] its rotation (body to world).
      num_bins / max_dist: lidar settings.
      mask: optional [M] bool; masked-out objects read nothing.

    Returns:
      [num_groups * num_bins] readings, group-major (group 0's bins first).
    """
    positions = positions[:, :2]
    world = jnp.concatenate([positions, jnp.zeros_like(positions[:, :1])], axis=1) - agent_xpos[None, :]
    ego = world @ agent_xmat  # row vectors: (R^T v)^T
    x, y = ego[:, 0], ego[:, 1]
    dist = jnp.sqrt(x * x + y * y)
    theta = jnp.mod(jnp.arctan2(y, x), 2 * jnp.pi)
    size = 2 * jnp.pi / num_bins
    b = jnp.floor(theta / size).astype(jnp.int32)
    alpha = (theta - b * size) / size
    sensor = jnp.maximum(0.0, max_dist - dist) / max_dist
    if mask is not None:
        sensor = jnp.where(mask, sensor, 0.0)
    bins = jnp.arange(num_bins)
    b = jnp.mod(b, num_bins)
    onehot = lambda k: (bins[None, :] == jnp.mod(k, num_bins)[:, None])  # noqa: E731
    reading = jnp.maximum(
        jnp.where(onehot(b), sensor[:, None], 0.0),
        jnp.maximum(jnp.where(onehot(b + 1), (alpha * sensor)[:, None], 0.0),
                    jnp.where(onehot(b - 1), ((1 - alpha) * sensor)[:, None], 0.0)),
    )  # [M, num_bins]
    member = jnp.asarray(np.arange(num_groups)[:, None] == np.asarray(group)[None, :])  # [G, M]
    out = jnp.max(jnp.where(member[:, :, None], reading[None, :, :], 0.0), axis=1)  # [G, num_bins]
    return out.reshape(-1)


__all__ = ["pseudo_lidar"]
