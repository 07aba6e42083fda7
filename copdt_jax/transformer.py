"""The DT policy pi_theta of CoPDT (Eq. 11, Eq. 12): OSRL's CDT with env-specific heads and a z prefix.

Sequence layout for a window of K steps (CoPDT's Eq. 13 order):

    [z] C_1 R_1 s_1 a_1  C_2 R_2 s_2 a_2 ... C_K R_K s_K a_K        length P + 4K, P = 1 if z_prefix

or, for Prompt-CDT (`segment_prefix`, prompt mode "segment"), the K_p steps of an expert segment first:

    c*_1 r*_1 s*_1 a*_1 ... c*_Kp r*_Kp s*_Kp a*_Kp  C_1 R_1 s_1 a_1 ...  length 4 K_p + 4K, P = 4 K_p

- C / R: linear embeddings of the (already scaled) CTG and RTG scalars;
- s: environment-specific state head (EnvMLP obs_dim -> state_head_dim) then Dense -> embed_dim;
- a: environment-specific action head (EnvMLP act_dim -> action_head_dim) then Dense -> embed_dim;
- a learned timestep embedding (max_timestep + 1 entries) is added to the 4 tokens of each step;
- z: ONE prefix token Dense(z) (no timestep); it conditions every later token through attention;
- a segment step: its per-step cost and reward (own linear embeddings: they are not to-go sums), state and
  action through the same env-specific heads and embeddings as the sequence, the timestep embedding of its
  index within the segment, plus one learned "prompt" vector; padded segment steps (mask 0) are never
  attended (Prompt-DT's prompt, with CDT's tokens).
Then embedding LayerNorm + dropout, `num_layers` pre-LN causal blocks, final LayerNorm (OSRL's CDT).

Mixed precision (`dtype="bfloat16"`): the blocks' matrix products (qkv, attention, out, MLP) run in bfloat16
while the parameters, the residual stream, LayerNorms, the softmax, embeddings and heads stay float32, the
usual recipe for transformers on accelerators (bfloat16 tensor-core matmuls; no loss scaling is needed since
bfloat16 keeps float32's exponent range).
The action distribution is read at the STATE token of each step (Dense -> action_head_dim -> env-specific
EnvMLP -> mean, log_std), the cost prediction at the ACTION token (Dense -> scalar, squared error in Eq. 12).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from copdt_jax.layers import EnvMLP

_dense_init = nn.initializers.normal(0.02)  # GPT / OSRL DecisionTransformer._init_weights


class CausalSelfAttention(nn.Module):
    """Multi-head causal self-attention. `x [..., T, E]`, `key_mask [..., T]` (True = may be attended).

    Training (deterministic=False) uses an einsum with a masked softmax, so dropout can act on the weights
    (and its backward pass was faster on CPU); the deterministic path calls `jax.nn.dot_product_attention`
    (same numbers; its forward was faster on CPU at batch 64, K 10, embed 128).
    A query whose keys are all masked gets uniform weights (finite), never NaN.
    """

    num_heads: int
    dropout: float = 0.0
    dtype: str = "float32"  # compute dtype of the matrix products

    @nn.compact
    def __call__(self, x: jax.Array, key_mask: jax.Array, deterministic: bool) -> jax.Array:
        *lead, t, e = x.shape
        dt = jnp.dtype(self.dtype)
        if e % self.num_heads:
            raise ValueError(f"embed_dim {e} is not divisible by num_heads {self.num_heads}")
        hd = e // self.num_heads
        qkv = nn.Dense(3 * e, kernel_init=_dense_init, dtype=dt, name="qkv")(x)
        q, k, v = jnp.split(qkv.reshape(*lead, t, 3, self.num_heads, hd), 3, axis=-3)
        q, k, v = (y.squeeze(-3) for y in (q, k, v))  # [..., T, H, hd]
        causal = jnp.tril(jnp.ones((t, t), bool))
        mask = causal & key_mask[..., None, None, :].astype(bool)  # [..., 1, T, T]
        if deterministic:
            flat = lambda y: y.reshape((-1,) + y.shape[-3:])  # dot_product_attention wants [B, T, H, D]
            m = jnp.broadcast_to(mask, (*lead, 1, t, t)).reshape((-1, 1, t, t))
            out = jax.nn.dot_product_attention(flat(q), flat(k), flat(v), mask=m).reshape(*lead, t, self.num_heads, hd)
        else:
            logits = jnp.einsum("...qhd,...khd->...hqk", q, k).astype(jnp.float32) * (hd ** -0.5)
            logits = jnp.where(mask, logits, jnp.finfo(logits.dtype).min)
            weights = jax.nn.softmax(logits, axis=-1)
            if self.dropout > 0.0:
                weights = nn.Dropout(self.dropout)(weights, deterministic=False)
            out = jnp.einsum("...hqk,...khd->...qhd", weights.astype(dt), v)
        return nn.Dense(e, kernel_init=_dense_init, dtype=dt, name="out")(out.reshape(*lead, t, e))


class Block(nn.Module):
    """Pre-LN transformer block: x + Drop(Attn(LN x)); x + Drop(MLP(LN x)), MLP = 4E GELU."""

    num_heads: int
    dropout: float = 0.0
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array, key_mask: jax.Array, deterministic: bool) -> jax.Array:
        e, dt = x.shape[-1], jnp.dtype(self.dtype)
        h = CausalSelfAttention(self.num_heads, self.dropout, self.dtype, name="attn")(
            nn.LayerNorm(name="ln_1")(x), key_mask, deterministic)
        x = x + nn.Dropout(self.dropout)(h, deterministic=deterministic).astype(x.dtype)
        h = nn.LayerNorm(name="ln_2")(x)
        h = nn.Dense(4 * e, kernel_init=_dense_init, dtype=dt, name="mlp_in")(h)
        h = nn.Dense(e, kernel_init=_dense_init, dtype=dt, name="mlp_out")(nn.gelu(h))
        return x + nn.Dropout(self.dropout)(h, deterministic=deterministic).astype(x.dtype)


class DecisionTransformer(nn.Module):
    """pi_theta (Eq. 11) with the cost head of Eq. 12.

    Attributes come from `DTConfig` plus the padded widths (`make_copdt_networks` fills them).
    `z_prefix=False` drops the prefix token (MTCDT / W/o PE: sequence length 4K). `segment_prefix=True`
    (Prompt-CDT) takes `z` as a `types.Prompts` segment (leaves [..., K_p, ...]) and prefixes its 4 K_p tokens.

    Call: `(ctg [..., K], rtg [..., K], obs [..., K, obs_dim], actions [..., K, act_dim], timesteps [..., K]
    int, mask [..., K], z [..., z_dim], env scalar int, deterministic bool)` with ctg/rtg the SCALED
    tokens (ctg * cost_scale, rtg * reward_scale) -> `(mean [..., K, act_dim], log_std [..., K, act_dim],
    cost_pred [..., K])`, log_std clipped to [min_log_std, max_log_std]. Steps with mask 0 are never
    attended (so left or right padding both work); their outputs are meaningless. Dropout draws from the
    flax rng stream "dropout" when `deterministic` is False.
    """

    n_env: int
    obs_dim: int
    act_dim: int
    embed_dim: int = 128
    num_layers: int = 3
    num_heads: int = 8
    state_head_dim: int = 64
    state_head_hidden: tuple[int, ...] = (128, 128, 128)
    action_head_dim: int = 32
    action_head_hidden: tuple[int, ...] = (128, 128, 128)
    action_out_hidden: tuple[int, ...] = (128, 128, 128)
    dropout: float = 0.1
    max_timestep: int = 1000
    min_log_std: float = -5.0
    max_log_std: float = 2.0
    z_prefix: bool = True
    segment_prefix: bool = False
    dtype: str = "float32"  # compute dtype of the transformer blocks ("bfloat16": mixed precision)

    @nn.compact
    def __call__(self, ctg, rtg, obs, actions, timesteps, mask, z, env, deterministic: bool = True):
        e = self.embed_dim
        if self.z_prefix and self.segment_prefix:
            raise ValueError("z_prefix and segment_prefix are exclusive")
        dense = lambda name: nn.Dense(e, kernel_init=_dense_init, name=name)
        time_embed = nn.Embed(self.max_timestep + 1, e, embedding_init=_dense_init, name="timestep_embed")
        state_head = EnvMLP(self.n_env, self.state_head_hidden, self.state_head_dim, name="state_head")
        action_head = EnvMLP(self.n_env, self.action_head_hidden, self.action_head_dim, name="action_head")
        state_embed, action_embed = dense("state_embed"), dense("action_embed")

        def step_tokens(c_tok, r_tok, obs, actions, timesteps):  # -> [..., K, 4, E]
            s_tok, a_tok = state_embed(state_head(obs, env)), action_embed(action_head(actions, env))
            time_emb = time_embed(jnp.clip(timesteps, 0, self.max_timestep))
            return jnp.stack([c_tok, r_tok, s_tok, a_tok], axis=-2) + time_emb[..., None, :]

        steps = step_tokens(dense("ctg_embed")(ctg[..., None]), dense("rtg_embed")(rtg[..., None]), obs, actions,
                            timesteps)
        *lead, k, _, _ = steps.shape
        seq = steps.reshape(*lead, 4 * k, e)
        key_mask = jnp.repeat(mask > 0, 4, axis=-1)  # [..., 4K]
        p = 0
        if self.z_prefix:
            z_tok = dense("z_embed")(z)[..., None, :]
            seq = jnp.concatenate([jnp.broadcast_to(z_tok, (*lead, 1, e)), seq], axis=-2)
            key_mask = jnp.concatenate([jnp.ones((*lead, 1), bool), key_mask], axis=-1)
            p = 1
        if self.segment_prefix:
            kp = z.rewards.shape[-1]
            n_lead = z.rewards.ndim - 1  # the segment's own leading axes, broadcast to the window's
            seg = jax.tree.map(lambda x: jnp.broadcast_to(x, (*lead, *x.shape[n_lead:])), z)
            prompt_vec = self.param("prompt_embed", _dense_init, (e,))
            seg_steps = step_tokens(dense("prompt_cost_embed")(seg.costs[..., None]),
                                    dense("prompt_reward_embed")(seg.rewards[..., None]), seg.obs, seg.actions,
                                    jnp.arange(kp)) + prompt_vec
            seq = jnp.concatenate([seg_steps.reshape(*lead, 4 * kp, e), seq], axis=-2)
            key_mask = jnp.concatenate([jnp.repeat(seg.mask > 0, 4, axis=-1), key_mask], axis=-1)
            p = 4 * kp
        x = nn.LayerNorm(name="embed_ln")(seq)
        x = nn.Dropout(self.dropout)(x, deterministic=deterministic)
        for i in range(self.num_layers):
            x = Block(self.num_heads, self.dropout, self.dtype, name=f"block_{i}")(x, key_mask, deterministic)
        x = nn.LayerNorm(name="final_ln")(x)
        x = x[..., p:, :].reshape(*lead, k, 4, e)
        h_state, h_action = x[..., 2, :], x[..., 3, :]
        a_in = nn.Dense(self.action_head_dim, name="action_out_proj")(h_state)
        out = EnvMLP(self.n_env, self.action_out_hidden, 2 * self.act_dim, name="action_out")(a_in, env)
        mean, log_std = jnp.split(out, 2, axis=-1)
        log_std = jnp.clip(log_std, self.min_log_std, self.max_log_std)
        cost_pred = nn.Dense(1, name="cost_head")(h_action)[..., 0]
        return mean, log_std, cost_pred
