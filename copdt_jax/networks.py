"""CoPDT's networks (Eq. 3-8, 11, 12, 29) and their brax-style factory.

    nets = make_copdt_networks(cfg, n_env, obs_dim, act_dim)   # frozen struct of flax modules
    params = init_params(nets, key)   # {"codecs", "prompt_encoder", "prompt_decoders", "cprtg", "dt"}
    z = prompt_encoding(nets, params["codecs"], params["prompt_encoder"], prompts, env)
    mean, log_std, cost = nets.dt.apply({"params": params["dt"]}, ctg, rtg, obs, act, t, mask, z, env)

Every params entry is the inner "params" collection: apply with `{"params": p}`. Observations and actions
are zero-padded to the widest environment (`obs_dim`, `act_dim`); env-specific modules take a scalar int
environment index (see `layers.py`); callers vmap over tasks.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import flax.linen as nn
import jax
import jax.numpy as jnp

from copdt_jax.config import CoPDTConfig
from copdt_jax.layers import MLP, EnvMLP
from copdt_jax.transformer import DecisionTransformer
from copdt_jax.types import Params, PRNGKey, Prompts


class Codecs(nn.Module):
    """Environment-specific codecs and inverse dynamics (Eq. 3, Eq. 4), ReLU MLPs of `hidden`.

    e_s: obs [..., obs_dim] -> [..., state_dim];  d_s: [..., state_dim] -> [..., obs_dim];
    e_a: act [..., act_dim] -> [..., action_dim]; d_a: [..., action_dim] -> [..., act_dim];
    g:   (e_s(s), e_s(s')) -> [..., action_dim] (predicts e_a(a)).
    Methods (use `apply(..., method="encode_state")` etc.): encode_state, decode_state, encode_action,
    decode_action, inverse_dynamics; `__call__(obs, actions, next_obs, env)` runs all and returns a dict.
    Params: {"e_s", "d_s", "e_a", "d_a", "g"}, each an EnvMLP tree stacked over n_env.
    """

    n_env: int
    obs_dim: int
    act_dim: int
    state_dim: int = 32
    action_dim: int = 2
    hidden: tuple[int, ...] = (128, 128, 128)

    def setup(self):
        mlp = lambda out: EnvMLP(self.n_env, self.hidden, out)
        self.e_s, self.d_s = mlp(self.state_dim), mlp(self.obs_dim)
        self.e_a, self.d_a = mlp(self.action_dim), mlp(self.act_dim)
        self.g = mlp(self.action_dim)

    def encode_state(self, obs, env):
        return self.e_s(obs, env)

    def decode_state(self, latent, env):
        return self.d_s(latent, env)

    def encode_action(self, actions, env):
        return self.e_a(actions, env)

    def decode_action(self, latent, env):
        return self.d_a(latent, env)

    def inverse_dynamics(self, latent, next_latent, env):
        return self.g(jnp.concatenate([latent, next_latent], axis=-1), env)

    def __call__(self, obs, actions, next_obs, env) -> dict[str, jax.Array]:
        """Returns es, es_next [..., state_dim], ea, g [..., action_dim], obs_rec [..., obs_dim],
        act_rec [..., act_dim]."""
        es, es_next = self.encode_state(obs, env), self.encode_state(next_obs, env)
        ea = self.encode_action(actions, env)
        return dict(es=es, es_next=es_next, ea=ea, obs_rec=self.decode_state(es, env),
                    act_rec=self.decode_action(ea, env), g=self.inverse_dynamics(es, es_next, env))


class PromptEncoder(nn.Module):
    """p_e (Eq. 5). Inputs are codec latents of the prompt: es [..., L, state_dim], ea [..., L, action_dim],
    rewards / costs / mask [..., L] -> z [..., z_dim].

    mode "prioritized": x_t = (es_t, ea_t, r_t) goes through p_s if c_t = 0 and p_u if c_t > 0 (both MLPs
    are evaluated and `where` routes, so a sub-encoder gets zero gradient from steps it did not take);
    z = mean of the routed outputs over valid steps (mask). "simple" (Simp PE): one MLP p over
    (es, ea, r, c). "none" (W/o PE): z = 0, no params. "segment" (Prompt-CDT): no encoder and no params;
    the DT reads the prompt's first K steps as tokens instead (`prompt_encoding`).
    """

    mode: Literal["prioritized", "simple", "none", "segment"] = "prioritized"
    z_dim: int = 16
    hidden: tuple[int, ...] = (256, 256, 256)

    @nn.compact
    def __call__(self, es, ea, rewards, costs, mask):
        if self.mode in ("none", "segment"):
            return jnp.zeros(es.shape[:-2] + (self.z_dim,), es.dtype)
        x = jnp.concatenate([es, ea, rewards[..., None]], axis=-1)
        if self.mode == "prioritized":
            z_safe = MLP(self.hidden, self.z_dim, name="p_s")(x)
            z_unsafe = MLP(self.hidden, self.z_dim, name="p_u")(x)
            z_t = jnp.where((costs > 0)[..., None], z_unsafe, z_safe)
        elif self.mode == "simple":
            z_t = MLP(self.hidden, self.z_dim, name="p")(jnp.concatenate([x, costs[..., None]], axis=-1))
        else:
            raise ValueError(f"unknown prompt mode {self.mode!r}")
        w = mask[..., None].astype(z_t.dtype)
        return (z_t * w).sum(-2) / jnp.maximum(w.sum(-2), 1.0)


class PromptDecoders(nn.Module):
    """f_s, f_r, f_c (Eq. 6): (es [..., state_dim], ea [..., action_dim], z [..., z_dim]) ->
    (next-state latent [..., state_dim], reward [...], cost [...]). Params {"f_s", "f_r", "f_c"}."""

    state_dim: int = 32
    hidden: tuple[int, ...] = (128, 128)

    @nn.compact
    def __call__(self, es, ea, z):
        x = jnp.concatenate([es, ea, jnp.broadcast_to(z, es.shape[:-1] + z.shape[-1:])], axis=-1)
        return (MLP(self.hidden, self.state_dim, name="f_s")(x), MLP(self.hidden, 1, name="f_r")(x)[..., 0],
                MLP(self.hidden, 1, name="f_c")(x)[..., 0])


class CPRTGGenerator(nn.Module):
    """q_phi (Eq. 7, Eq. 29): a Gaussian over the scaled RTG at every step of a sequence.

    Call: `(ctg [..., T], rtg [..., T], obs [..., T, obs_dim], actions [..., T, act_dim], mask [..., T],
    z [..., z_dim], env scalar)` with SCALED ctg/rtg -> `(mean [..., T], log_std [..., T])`.
    Position t sees ctg_t, the env-specific state head of s_t, z, one_hot(env) and the flattened
    `hist_len` previous steps (ctg, rtg, state_head(s), a, mask) of the sequence (zeros before its
    start and on mask-0 steps); it never sees rtg_t, a_t or later steps. With `hist_len = K - 1` the input
    is exactly the DT's context minus (R_t, a_t): a training window yields K targets, and at deployment
    the output at the current step's position is the one to use. log_std is clipped to
    [min_log_std, max_log_std]; mode "deterministic" (Det CP) uses the mean only.
    """

    n_env: int
    obs_dim: int
    act_dim: int
    hist_len: int = 19
    state_head_dim: int = 64
    state_head_hidden: tuple[int, ...] = (128, 128, 128)
    hidden: tuple[int, ...] = (1024, 256, 128)
    min_log_std: float = -5.0
    max_log_std: float = 2.0
    mode: Literal["gaussian", "deterministic", "fixed"] = "gaussian"

    @nn.compact
    def __call__(self, ctg, rtg, obs, actions, mask, z, env):
        feat = EnvMLP(self.n_env, self.state_head_hidden, self.state_head_dim, name="state_head")(obs, env)
        m = mask[..., None].astype(feat.dtype)
        step = jnp.concatenate([ctg[..., None], rtg[..., None], feat, actions], axis=-1) * m
        step = jnp.concatenate([step, m], axis=-1)  # [..., T, F]
        *lead, t, f = step.shape
        h = self.hist_len
        padded = jnp.pad(step, [(0, 0)] * len(lead) + [(h, 0), (0, 0)])
        idx = jnp.arange(t)[:, None] + jnp.arange(h)[None, :]  # row t: padded[t:t+h] = steps t-h .. t-1
        hist = padded[..., idx, :].reshape(*lead, t, h * f)
        onehot = jnp.broadcast_to(jax.nn.one_hot(env, self.n_env, dtype=feat.dtype), (*lead, t, self.n_env))
        zb = jnp.broadcast_to(z[..., None, :], (*lead, t, z.shape[-1]))
        x = jnp.concatenate([ctg[..., None], feat, zb, hist, onehot], axis=-1)
        out = MLP(self.hidden, 2, name="mlp")(x)
        return out[..., 0], jnp.clip(out[..., 1], self.min_log_std, self.max_log_std)


@dataclasses.dataclass(frozen=True)
class CoPDTNetworks:
    """The five CoPDT modules plus the padded sizes they were built for (hashable, static)."""

    codecs: Codecs
    prompt_encoder: PromptEncoder
    prompt_decoders: PromptDecoders
    cprtg: CPRTGGenerator
    dt: DecisionTransformer
    n_env: int
    obs_dim: int
    act_dim: int
    z_dim: int
    context_len: int


def make_copdt_networks(cfg: CoPDTConfig, n_env: int, obs_dim: int, act_dim: int) -> CoPDTNetworks:
    """Builds all CoPDT modules from `cfg` for `n_env` environments padded to (obs_dim, act_dim)."""
    c, p, q, d = cfg.codec, cfg.prompt, cfg.cprtg, cfg.dt
    return CoPDTNetworks(
        codecs=Codecs(n_env, obs_dim, act_dim, c.state_dim, c.action_dim, tuple(c.hidden)),
        prompt_encoder=PromptEncoder(p.mode, p.z_dim, tuple(p.encoder_hidden)),
        prompt_decoders=PromptDecoders(c.state_dim, tuple(p.decoder_hidden)),
        cprtg=CPRTGGenerator(n_env, obs_dim, act_dim, d.context_len - 1, q.state_head_dim,
                             tuple(q.state_head_hidden), tuple(q.hidden), q.min_log_std, q.max_log_std, q.mode),
        dt=DecisionTransformer(
            n_env, obs_dim, act_dim, d.embed_dim, d.num_layers, d.num_heads, d.state_head_dim,
            tuple(d.state_head_hidden), d.action_head_dim, tuple(d.action_head_hidden), tuple(d.action_out_hidden),
            d.dropout, d.max_timestep, d.min_log_std, d.max_log_std, z_prefix=p.has_encoder,
            segment_prefix=p.mode == "segment", dtype=d.compute_dtype),
        n_env=n_env, obs_dim=obs_dim, act_dim=act_dim, z_dim=p.z_dim, context_len=d.context_len)


def init_params(networks: CoPDTNetworks, key: PRNGKey) -> dict[str, Params]:
    """Initialises every component; returns {"codecs", "prompt_encoder", "prompt_decoders", "cprtg", "dt"}
    (each the "params" collection; "prompt_encoder" is {} in mode "none")."""
    n = networks
    key_c, key_pe, key_pd, key_q, key_dt = jax.random.split(key, 5)
    k, zd = n.context_len, n.z_dim
    sd, ad = n.codecs.state_dim, n.codecs.action_dim
    obs, act = jnp.zeros((1, n.obs_dim)), jnp.zeros((1, n.act_dim))
    s1, z = jnp.zeros((1, k)), jnp.zeros((zd,))
    if n.prompt_encoder.mode == "segment":  # the DT's prompt is a K-step segment (Prompt-CDT)
        z = Prompts(obs=jnp.zeros((k, n.obs_dim)), actions=jnp.zeros((k, n.act_dim)), rewards=jnp.zeros(k),
                    costs=jnp.zeros(k), mask=jnp.ones(k))
    obs_k, act_k = jnp.zeros((1, k, n.obs_dim)), jnp.zeros((1, k, n.act_dim))
    init = lambda mod, key_i, *args: mod.init(key_i, *args).get("params", {})
    return {
        "codecs": init(n.codecs, key_c, obs, act, obs, 0),
        "prompt_encoder": init(n.prompt_encoder, key_pe, jnp.zeros((2, sd)), jnp.zeros((2, ad)), jnp.zeros(2),
                               jnp.zeros(2), jnp.ones(2)),
        "prompt_decoders": init(n.prompt_decoders, key_pd, jnp.zeros((1, sd)), jnp.zeros((1, ad)), jnp.zeros((zd,))),
        "cprtg": init(n.cprtg, key_q, s1, s1, obs_k, act_k, s1, jnp.zeros((zd,)), 0),
        "dt": init(n.dt, key_dt, s1, s1, obs_k, act_k, jnp.zeros((1, k), jnp.int32), s1, z, 0),
    }


def mask_columns(x: jax.Array, col_mask: jax.Array | None) -> jax.Array:
    """Zeroes padded columns: x [..., D] * col_mask [D] (no-op when col_mask is None)."""
    return x if col_mask is None else x * col_mask.astype(x.dtype)


def prompt_encoding(networks: CoPDTNetworks, codec_params: Params, encoder_params: Params, prompts: Prompts,
                    env: jax.Array | int, obs_mask: jax.Array | None = None,
                    act_mask: jax.Array | None = None) -> jax.Array:
    """z = p_e(tau*) (Eq. 5, Algorithm 1/2): encodes the prompt's states/actions with env `env`'s e_s, e_a,
    then applies p_e. prompts leaves [..., L, ...] -> z [..., z_dim]. obs_mask / act_mask: optional column
    masks [obs_dim] / [act_dim] of env (padded columns are zeroed first).

    Prompt mode "segment" (Prompt-CDT): the prompt's first K (= context_len) steps themselves, padded columns
    zeroed (a `Prompts` with leaves [..., K, ...]), which the DT embeds as prefix tokens."""
    if networks.prompt_encoder.mode == "segment":
        k = networks.context_len
        return Prompts(obs=mask_columns(prompts.obs[..., :k, :], obs_mask),
                       actions=mask_columns(prompts.actions[..., :k, :], act_mask), rewards=prompts.rewards[..., :k],
                       costs=prompts.costs[..., :k], mask=prompts.mask[..., :k])
    if networks.prompt_encoder.mode == "none":
        return jnp.zeros(prompts.rewards.shape[:-1] + (networks.z_dim,), jnp.float32)
    cp = {"params": codec_params}
    es = networks.codecs.apply(cp, mask_columns(prompts.obs, obs_mask), env, method="encode_state")
    ea = networks.codecs.apply(cp, mask_columns(prompts.actions, act_mask), env, method="encode_action")
    return networks.prompt_encoder.apply({"params": encoder_params}, es, ea, prompts.rewards, prompts.costs,
                                         prompts.mask)
