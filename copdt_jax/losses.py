"""CoPDT's losses as pure functions `loss(params, batch, key, *, networks, ...) -> (loss, metrics)`.

Every loss takes the batch of ONE task (or, for the codecs, one environment): a `TaskBatch` slice whose
`env` and `reward_scale` are scalars and whose payload leaves have leading axis B (prompts: P). The
caller vmaps over tasks (params broadcast, batch and key mapped) and averages. Hyper-parameters are
keyword arguments to bind with `functools.partial`; frozen upstream params (`frozen`) are passed at call
time (inside the jitted step) so they are traced, not baked in as constants.

Column masks `obs_mask` / `act_mask` may be the full [n_env, dim] tables (the row of `batch.env` is taken)
or that row [dim]; None means every column is real. Padded input columns are zeroed before use and
padded output columns are left out of every error, so garbage in padded columns changes nothing.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from copdt_jax.networks import CoPDTNetworks, mask_columns, prompt_encoding
from copdt_jax.types import Metrics, Params, PRNGKey, TaskBatch

_LOG_2PI = math.log(2.0 * math.pi)


def _mask_row(mask, env, width: int) -> jax.Array:
    if mask is None:
        return jnp.ones((width,), jnp.float32)
    mask = jnp.asarray(mask, jnp.float32)
    return mask[env] if mask.ndim == 2 else mask


def masked_mse(pred: jax.Array, target: jax.Array, col_mask: jax.Array | None = None,
               row_mask: jax.Array | None = None) -> jax.Array:
    """Mean squared error over real columns and valid rows: pred/target [..., D], col_mask [D], row_mask [...]."""
    se = (pred - target) ** 2
    cols = jnp.ones(se.shape[-1:], se.dtype) if col_mask is None else col_mask.astype(se.dtype)
    rows = jnp.ones(se.shape[:-1], se.dtype) if row_mask is None else row_mask.astype(se.dtype)
    total = (se * cols * rows[..., None]).sum()
    return total / jnp.maximum(rows.sum() * cols.sum(), 1.0)


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """sum(x * mask) / max(sum(mask), 1)."""
    mask = mask.astype(x.dtype)
    return (x * mask).sum() / jnp.maximum(mask.sum(), 1.0)


def gaussian_log_prob(x, mean, log_std, col_mask=None) -> jax.Array:
    """log N(x | mean, exp(log_std)^2) summed over the last axis (real columns only): [..., D] -> [...]."""
    lp = -0.5 * ((x - mean) * jnp.exp(-log_std)) ** 2 - log_std - 0.5 * _LOG_2PI
    return (lp if col_mask is None else lp * col_mask).sum(-1)


def gaussian_entropy(log_std, col_mask=None) -> jax.Array:
    """Entropy of a diagonal Gaussian, 0.5 * log(2 pi e sigma^2) per real column, summed: [..., D] -> [...]."""
    h = 0.5 * (_LOG_2PI + 1.0) + log_std
    return (h if col_mask is None else h * col_mask).sum(-1)


def codec_loss(params: Params, batch: TaskBatch, key: PRNGKey, *, networks: CoPDTNetworks,
               obs_mask=None, act_mask=None) -> tuple[jax.Array, Metrics]:
    """Eq. 3 + Eq. 4 for one environment (`batch.env`, `batch.transitions` [B, ...]; `task` unused).

    action_recon (Eq. 3)      = MSE(d_a(e_a(a)), a) over real action columns;
    state_recon (Eq. 4, 1st)  = MSE(d_s(e_s(s)), s) over real obs columns;
    inverse_dynamics (Eq. 4)  = MSE(g(e_s(s), e_s(s')), sg[e_a(a)]).
    The paper updates (e_a, d_a) with Eq. 3 only and (e_s, d_s, g) with Eq. 4, so e_a(a) is a
    stop-gradient target in Eq. 4; the two parameter sets are then disjoint and one optimiser on the sum
    reproduces both updates (up to the optimiser's global-norm clipping, which sees both).
    params: the "codecs" tree. Returns (action_recon + state_recon + inverse_dynamics, metrics).
    """
    del key  # Deterministic.
    tr, env = batch.transitions, batch.env
    om, am = _mask_row(obs_mask, env, tr.obs.shape[-1]), _mask_row(act_mask, env, tr.actions.shape[-1])
    obs, next_obs, actions = mask_columns(tr.obs, om), mask_columns(tr.next_obs, om), mask_columns(tr.actions, am)
    out = networks.codecs.apply({"params": params}, obs, actions, next_obs, env)
    action_recon = masked_mse(out["act_rec"], actions, am)
    state_recon = masked_mse(out["obs_rec"], obs, om)
    inverse_dynamics = masked_mse(out["g"], jax.lax.stop_gradient(out["ea"]))
    loss = action_recon + state_recon + inverse_dynamics
    return loss, {"codec_loss": loss, "action_recon": action_recon, "state_recon": state_recon,
                  "inverse_dynamics": inverse_dynamics}


def _batch_z(networks: CoPDTNetworks, frozen: Params, encoder_params: Params, batch: TaskBatch, b: int,
             obs_mask, act_mask) -> jax.Array:
    """z for each of the B batch items [B, z_dim]: the batch's precomputed `z` [B, z_dim] if set (p_e frozen),
    else p_e of the task's P prompts, shared round-robin (item i uses prompt i mod P). Zeros in prompt mode
    "none" or when the batch carries neither. In mode "segment" (Prompt-CDT) the "z" of an item is its
    K-step prompt segment (`prompt_encoding`), a `Prompts` with leaves [B, K, ...]."""
    mode = networks.prompt_encoder.mode
    if mode == "none":
        return jnp.zeros((b, networks.z_dim), jnp.float32)
    if batch.z is not None:
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (b, *x.shape[1:])), batch.z)
    if batch.prompts is None:
        if mode == "segment":
            raise ValueError("prompt mode 'segment' needs the batch's prompts (or precomputed segments as batch.z)")
        return jnp.zeros((b, networks.z_dim), jnp.float32)
    pr = batch.prompts
    om, am = _mask_row(obs_mask, batch.env, pr.obs.shape[-1]), _mask_row(act_mask, batch.env, pr.actions.shape[-1])
    z = prompt_encoding(networks, frozen["codecs"], encoder_params, pr, batch.env, om, am)  # [P, z_dim]
    return jax.tree.map(lambda x: x[jnp.arange(b) % x.shape[0]], z)


def prompt_loss(params: Params, batch: TaskBatch, key: PRNGKey, *, networks: CoPDTNetworks, frozen: Params,
                obs_mask=None, act_mask=None) -> tuple[jax.Array, Metrics]:
    """Eq. 6 through Eq. 5 for one task.

    params: {"prompt_encoder", "prompt_decoders"}; frozen: {"codecs"} (trained by Eq. 3/4, not updated).
    batch: transitions [B, ...] and prompts [P, L, ...] of the task. As in Algorithm 1, states and actions
    are first encoded with the env's e_s / e_a; z = p_e(tau*) (item i uses prompt i mod P);
    state_mse = MSE(f_s(e_s(s), e_a(a), z), e_s(s')), reward_mse = MSE(f_r, r), cost_mse = MSE(f_c, c).
    """
    del key
    tr, env = batch.transitions, batch.env
    b = tr.rewards.shape[0]
    codecs = jax.lax.stop_gradient(frozen["codecs"])
    om, am = _mask_row(obs_mask, env, tr.obs.shape[-1]), _mask_row(act_mask, env, tr.actions.shape[-1])
    cp = {"params": codecs}
    es = networks.codecs.apply(cp, mask_columns(tr.obs, om), env, method="encode_state")
    es_next = networks.codecs.apply(cp, mask_columns(tr.next_obs, om), env, method="encode_state")
    ea = networks.codecs.apply(cp, mask_columns(tr.actions, am), env, method="encode_action")
    # p_e is trained here, so z always comes from the prompts (a precomputed batch.z is ignored).
    z = _batch_z(networks, {"codecs": codecs}, params["prompt_encoder"], batch.replace(z=None), b, obs_mask,
                 act_mask)
    s_pred, r_pred, c_pred = networks.prompt_decoders.apply({"params": params["prompt_decoders"]}, es, ea, z)
    state_mse = masked_mse(s_pred, es_next)
    reward_mse = jnp.mean((r_pred - tr.rewards) ** 2)
    cost_mse = jnp.mean((c_pred - tr.costs) ** 2)
    loss = state_mse + reward_mse + cost_mse
    return loss, {"prompt_loss": loss, "state_mse": state_mse, "reward_mse": reward_mse, "cost_mse": cost_mse,
                  "z_norm": jnp.linalg.norm(z, axis=-1).mean()}


def _window_tokens(batch: TaskBatch, cost_scale: float, obs_mask, act_mask):
    w, env = batch.windows, batch.env
    om, am = _mask_row(obs_mask, env, w.obs.shape[-1]), _mask_row(act_mask, env, w.actions.shape[-1])
    return (w.ctg * cost_scale, w.rtg * batch.reward_scale, mask_columns(w.obs, om),
            mask_columns(w.actions, am), am)


def cprtg_nll(params: Params, batch: TaskBatch, key: PRNGKey, *, networks: CoPDTNetworks, frozen: Params,
              cost_scale: float = 0.01, obs_mask=None, act_mask=None) -> tuple[jax.Array, Metrics]:
    """Eq. 8 / Eq. 29 for one task: -log q_phi(R_t | C_t, s_t, z, tau_{-K:t}, i), mean over valid steps.

    params: the "cprtg" tree; frozen: {"codecs", "prompt_encoder"} (for z; unused when batch.z is set).
    batch.windows [B, K]: every
    valid step t of a window is a target, with the window's earlier steps as its history (see
    `CPRTGGenerator`). Target: rtg * reward_scale; input CTG: ctg * cost_scale. In mode "deterministic"
    (Det CP) the loss is MSE(mean, target) instead.
    """
    del key
    w = batch.windows
    z = jax.lax.stop_gradient(
        _batch_z(networks, frozen, frozen.get("prompt_encoder", {}), batch, w.mask.shape[0], obs_mask, act_mask))
    ctg, rtg, obs, actions, _ = _window_tokens(batch, cost_scale, obs_mask, act_mask)
    mean, log_std = networks.cprtg.apply({"params": params}, ctg, rtg, obs, actions, w.mask, z, batch.env)
    err = rtg - mean
    mse = masked_mean(err ** 2, w.mask)
    nll = masked_mean(0.5 * (err * jnp.exp(-log_std)) ** 2 + log_std + 0.5 * _LOG_2PI, w.mask)
    loss = mse if networks.cprtg.mode == "deterministic" else nll
    return loss, {"cprtg_loss": loss, "cprtg_nll": nll, "cprtg_mse": mse,
                  "cprtg_std": masked_mean(jnp.exp(log_std), w.mask)}


def dt_loss(params: Params, batch: TaskBatch, key: PRNGKey, *, networks: CoPDTNetworks, frozen: Params,
            lambda_h: float = 0.1, lambda_c: float = 0.02, cost_scale: float = 0.01, obs_mask=None,
            act_mask=None, deterministic: bool = False) -> tuple[jax.Array, Metrics]:
    """Eq. 12 for one task: mean over valid steps of -log pi(a_t) - lambda_h H[pi] + lambda_c (c_hat - c_t)^2.

    params: the "dt" tree; frozen: {"codecs", "prompt_encoder"} (for z; unused when batch.z is set, as in
    the policy stage where p_e is frozen and z precomputed per trajectory); key: dropout key (unused when
    `deterministic`). batch.windows [B, K]: tokens C = ctg * cost_scale, R = rtg * reward_scale, s, a.
    Log-prob and entropy sum over the env's real action columns; windows' mask excludes padding steps.
    metrics: nll, entropy, cost_mse, action_mse (mean vs a over real columns).
    """
    w = batch.windows
    z = jax.lax.stop_gradient(
        _batch_z(networks, frozen, frozen.get("prompt_encoder", {}), batch, w.mask.shape[0], obs_mask, act_mask))
    ctg, rtg, obs, actions, am = _window_tokens(batch, cost_scale, obs_mask, act_mask)
    mean, log_std, cost_pred = networks.dt.apply(
        {"params": params}, ctg, rtg, obs, actions, w.timesteps, w.mask, z, batch.env,
        deterministic=deterministic, rngs=None if deterministic else {"dropout": key})
    nll = masked_mean(-gaussian_log_prob(actions, mean, log_std, am), w.mask)
    entropy = masked_mean(gaussian_entropy(log_std, am), w.mask)
    cost_mse = masked_mean((cost_pred - w.costs) ** 2, w.mask)
    loss = nll - lambda_h * entropy + lambda_c * cost_mse
    return loss, {"dt_loss": loss, "nll": nll, "entropy": entropy, "cost_mse": cost_mse,
                  "action_mse": masked_mse(mean, actions, am, w.mask)}


def environment_identification_errors(codec_params: Params, networks: CoPDTNetworks, obs: jax.Array,
                                      actions: jax.Array, next_obs: jax.Array, mask: jax.Array | None = None,
                                      candidates: jax.Array | None = None, obs_mask=None,
                                      act_mask=None) -> jax.Array:
    """Eq. 30: per-environment mean reconstruction + inverse-dynamics error of one trajectory.

    obs/next_obs [T, obs_dim], actions [T, act_dim] (zero-padded), mask [T] (valid steps; None = all).
    candidates: optional bool [n_env] (e.g. `candidates_by_width`); other envs get +inf. obs_mask /
    act_mask: optional [n_env, dim] tables (each env's errors use its own row). Returns errors [n_env]
    (action_recon + state_recon + inverse_dynamics, each a mean over valid steps); take the argmin.
    """
    n = networks.n_env
    t = obs.shape[0]
    mask = jnp.ones((t,), jnp.float32) if mask is None else mask
    om = jnp.ones((n, obs.shape[-1])) if obs_mask is None else jnp.asarray(obs_mask, jnp.float32)
    am = jnp.ones((n, actions.shape[-1])) if act_mask is None else jnp.asarray(act_mask, jnp.float32)

    def one(env, om_e, am_e):
        o, o2, a = obs * om_e, next_obs * om_e, actions * am_e
        out = networks.codecs.apply({"params": codec_params}, o, a, o2, env)
        return (masked_mse(out["act_rec"], a, am_e, mask) + masked_mse(out["obs_rec"], o, om_e, mask)
                + masked_mse(out["g"], out["ea"], None, mask))

    errors = jax.vmap(one)(jnp.arange(n), om, am)
    return errors if candidates is None else jnp.where(candidates, errors, jnp.inf)


def candidates_by_width(obs_mask: jax.Array, act_mask: jax.Array, obs_width: int, act_width: int) -> jax.Array:
    """Appendix C's filter: envs whose real (obs, act) widths equal the unknown env's -> bool [n_env]."""
    return (jnp.sum(obs_mask, -1) == obs_width) & (jnp.sum(act_mask, -1) == act_width)
