"""GAE and the PPO-Lagrangian loss, pure module-level functions (hyperparameters bound with `partial`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from train.networks import Networks, gaussian_entropy, gaussian_log_prob


def compute_gae(rewards: jax.Array, values: jax.Array, next_values: jax.Array, terminations: jax.Array,
                dones: jax.Array, gamma: float, lam: float) -> tuple[jax.Array, jax.Array]:
    """Generalised advantage estimates over a [T, B] unroll.

    delta_t = r_t + gamma * (1 - term_t) * V(s'_t) - V(s_t), with s'_t the true next state (before any
    auto-reset), so a time-limit truncation bootstraps from V(s'_t) and a termination does not;
    A_t = delta_t + gamma * lam * (1 - done_t) * A_{t+1}, with done_t = termination or truncation (the
    recursion never crosses an episode boundary) and A_T = 0 (the unroll's last step is bootstrapped by its
    own V(s'_{T-1})).

    Args: all [T, B] float arrays. Returns: (advantages, value targets = advantages + values), [T, B].
    """
    deltas = rewards + gamma * (1.0 - terminations) * next_values - values

    def step(acc, xs):
        delta, done = xs
        acc = delta + gamma * lam * (1.0 - done) * acc
        return acc, acc

    _, adv = jax.lax.scan(step, jnp.zeros_like(deltas[0]), (deltas, dones), reverse=True)
    return adv, adv + values


@struct.dataclass
class PPOBatch:
    """One minibatch, leaves [N, ...]: normalised obs, raw sampled actions, behaviour log-probs,
    reward/cost advantages and value targets."""

    nobs: jax.Array
    actions: jax.Array
    logp: jax.Array
    adv_r: jax.Array
    adv_c: jax.Array
    target_r: jax.Array
    target_c: jax.Array


def _standardise(x: jax.Array) -> jax.Array:
    return (x - x.mean()) / (x.std() + 1e-8)


def ppo_lagrangian_loss(params, batch: PPOBatch, lagrangian: jax.Array, *, networks: Networks,
                        clip_eps: float, vf_coef: float, ent_coef: float, normalize_advantages: bool = True,
                        rescale: bool = True) -> tuple[jax.Array, dict]:
    """PPO clipped surrogate on the Lagrangian advantage A = (A_r - lambda * A_c) / (1 + lambda).

    A_r and A_c are standardised per minibatch (each on its own, as FSRL) when `normalize_advantages`;
    `rescale` divides by (1 + lambda) (Stooke et al.'s rescaling, FSRL `rescaling=True`). lambda enters as
    a constant (no gradient). Value losses: 0.5 * MSE for both critics, weighted by `vf_coef`.
    Returns (loss, metrics) with the reward and cost terms reported separately.
    """
    lam = jax.lax.stop_gradient(lagrangian)
    mean, log_std = networks.actor(params["actor"], batch.nobs)
    logp = gaussian_log_prob(batch.actions, mean, log_std)
    log_ratio = logp - batch.logp
    ratio = jnp.exp(log_ratio)
    adv_r, adv_c = batch.adv_r, batch.adv_c
    if normalize_advantages:
        adv_r, adv_c = _standardise(adv_r), _standardise(adv_c)
    adv = adv_r - lam * adv_c
    if rescale:
        adv = adv / (1.0 + lam)
    surrogate = jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * adv)
    actor_loss = -surrogate.mean()
    entropy = gaussian_entropy(log_std).mean()

    v_r = networks.critic(params["critic_r"], batch.nobs)
    v_c = networks.critic(params["critic_c"], batch.nobs)
    value_loss_r = 0.5 * jnp.mean((v_r - batch.target_r) ** 2)
    value_loss_c = 0.5 * jnp.mean((v_c - batch.target_c) ** 2)
    loss = actor_loss + vf_coef * (value_loss_r + value_loss_c) - ent_coef * entropy
    metrics = {
        "loss/total": loss,
        "loss/actor": actor_loss,
        "loss/actor_reward": -jnp.mean(ratio * adv_r),
        "loss/actor_cost": jnp.mean(ratio * adv_c),
        "loss/value_reward": value_loss_r,
        "loss/value_cost": value_loss_c,
        "policy/entropy": entropy,
        "policy/approx_kl": jnp.mean((ratio - 1.0) - log_ratio),
        "policy/clip_fraction": jnp.mean((jnp.abs(ratio - 1.0) > clip_eps).astype(jnp.float32)),
    }
    return loss, metrics


__all__ = ["PPOBatch", "compute_gae", "ppo_lagrangian_loss"]
