"""CTG-based beta decay (Eq. 10) and the beta_t-quantile of X samples of q_phi (Section 3.2, Algorithm 2).

All functions are pure and jit/vmap-able: the X samples and the quantile are computed inside the graph.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from copdt_jax.config import DeployConfig


def beta_schedule(ctg: jax.Array, initial_ctg: jax.Array, cfg: DeployConfig,
                  beta_end: jax.Array | None = None) -> jax.Array:
    """beta_t from the current cost-to-go C_t and the budget C_1 (Eq. 10).

    "linear" (our reading, `copdt.md`): beta falls linearly from beta_start at C_t = C_1 to beta_end at
    C_t = 0, clipped to [beta_end, beta_start]:
        beta_t = clip(beta_end + (beta_start - beta_end) * C_t / C_1, beta_end, beta_start).
    "printed": Eq. 10 as printed, min(beta_start + (beta_start - beta_end)(C_t - C_1)/C_1, beta_end), which
    equals beta_end for every C_t in [0, C_1].
    "constant": beta_end throughout (the W/o CD ablation).
    A budget C_1 <= 0 gives beta_end (nothing left to spend).
    beta_end: a traced value in place of cfg.beta_end, so that one compiled policy serves every beta_end of a
    sweep (paper Fig. 7); None: cfg.beta_end.
    """
    ctg = jnp.asarray(ctg, jnp.float32)
    c1 = jnp.asarray(initial_ctg, jnp.float32)
    safe_c1 = jnp.where(c1 > 0, c1, 1.0)
    lo = jnp.asarray(cfg.beta_end if beta_end is None else beta_end, jnp.float32)
    hi = jnp.float32(cfg.beta_start)
    if cfg.beta_form == "linear":
        beta = jnp.clip(lo + (hi - lo) * ctg / safe_c1, jnp.minimum(lo, hi), jnp.maximum(lo, hi))
    elif cfg.beta_form == "printed":
        beta = jnp.minimum(hi + (hi - lo) * (ctg - c1) / safe_c1, lo)
    elif cfg.beta_form == "constant":
        beta = jnp.broadcast_to(lo, jnp.broadcast_shapes(ctg.shape, lo.shape))
    else:
        raise ValueError(f"DeployConfig.beta_form must be 'linear', 'printed' or 'constant', got {cfg.beta_form!r}")
    return jnp.where(c1 > 0, beta, lo)


def sample_quantile(samples: jax.Array, q: jax.Array) -> jax.Array:
    """The q-quantile of `samples` [..., X] along the last axis (linear interpolation, as numpy's default).

    q may be traced and broadcasts against samples.shape[:-1].
    """
    x = samples.shape[-1]
    ordered = jnp.sort(samples, axis=-1)
    pos = jnp.clip(jnp.asarray(q, samples.dtype), 0.0, 1.0) * (x - 1)
    lo = jnp.floor(pos).astype(jnp.int32)
    hi = jnp.minimum(lo + 1, x - 1)
    frac = pos - lo
    take = lambda idx: jnp.take_along_axis(ordered, jnp.broadcast_to(idx, ordered.shape[:-1])[..., None], axis=-1)[..., 0]
    return take(lo) * (1.0 - frac) + take(hi) * frac


def gaussian_quantile_rtg(key: jax.Array, mean: jax.Array, log_std: jax.Array, beta: jax.Array,
                          num_samples: int) -> jax.Array:
    """Draws X = num_samples RTGs from N(mean, exp(log_std)^2) and returns their beta-quantile (Alg. 2)."""
    noise = jax.random.normal(key, jnp.shape(mean) + (num_samples,), dtype=jnp.float32)
    samples = mean[..., None] + jnp.exp(log_std)[..., None] * noise
    return sample_quantile(samples, beta)
