"""CoPDT deployment (Algorithm 2) as a pure, vmappable step.

    init, act = make_policy(networks, cfg, obs_mask, act_mask)
    state = init(params, episode_input, key)                      # once per episode: z = p_e(tau*) (Eq. 5)
    action, state = act(params, state, obs, last_cost, key)       # every step

Each step: C_t = C_{t-1} - c_{t-1}; beta_t from the CTG (Eq. 10, `cprtg.beta_schedule`); X samples of
q_phi(. | tau_{-K:t}, C_t, s_t, z, i) and their beta_t-quantile as the RTG token (inside the graph); the DT's
Gaussian head gives the action (its mean, or a sample: `DeployConfig.action`). The rolling K-step context
is left-padded (mask 0 on empty slots), newest step last, as the DT attends only to mask-1 steps.

The generated RTG token is clipped to the data's RTG support at timestep t when the episode input carries
it (`rtg_low` / `rtg_high` from `dataset.rtg_support`, which trained models store) and
`DeployConfig.clip_rtg_to_support` is on: without it, q_phi conditioned on its own beta-quantile tokens can
drift out of the data's range over a long episode (seen as an RTG of 1e5+ after 900 steps of a CPU-trained
Swimmer model) and the DT then acts on an out-of-distribution token.

`episode_input` is an `EpisodeInput` (one per episode; stack them with a leading axis for vmap).
`params` is the dict of all components {"codecs", "prompt_encoder", "cprtg", "dt"}.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from copdt_jax.config import CoPDTConfig
from copdt_jax.cprtg import beta_schedule, gaussian_quantile_rtg
from copdt_jax.networks import CoPDTNetworks, prompt_encoding
from copdt_jax.types import Params, Prompts


@struct.dataclass
class EpisodeInput:
    """What one episode needs: budget C_1, environment index i, the task's RTG scale, the prompt tau*
    (leaves [L, ...]), for cprtg.mode "fixed" (CDT-style hand-set RTG) the initial target return, and
    optionally the task's RTG-token support per timestep (`rtg_low` / `rtg_high` [T + 1], None: no clip) and
    a traced beta_end in place of `DeployConfig.beta_end` (Eq. 10; None: the config's), so that one compiled
    deployment step serves a whole beta sweep."""

    budget: jax.Array
    env: jax.Array
    reward_scale: jax.Array
    prompt: Prompts
    target_return: jax.Array
    rtg_low: jax.Array | None = None
    rtg_high: jax.Array | None = None
    beta_end: jax.Array | None = None


@struct.dataclass
class PolicyState:
    """Rolling context (leaves [K, ...], newest last) and episode constants."""

    obs: jax.Array
    actions: jax.Array
    ctg: jax.Array  # un-scaled C
    rtg: jax.Array  # scaled RTG tokens
    timesteps: jax.Array
    mask: jax.Array
    z: jax.Array
    env: jax.Array
    reward_scale: jax.Array
    budget: jax.Array
    cost_to_go: jax.Array  # C_t before the current step's cost
    fixed_rtg: jax.Array  # remaining hand-set return (mode "fixed"), un-scaled
    t: jax.Array
    rtg_low: jax.Array | None = None  # RTG-token support per timestep [T + 1] (None: no clip)
    rtg_high: jax.Array | None = None
    beta_end: jax.Array | None = None  # None: DeployConfig.beta_end


def _push(buf: jax.Array, value: jax.Array) -> jax.Array:
    """Drops the oldest slot and writes `value` as the newest."""
    return jnp.concatenate([buf[1:], value[None].astype(buf.dtype)], axis=0)


def make_policy(networks: CoPDTNetworks, cfg: CoPDTConfig, obs_mask: jax.Array, act_mask: jax.Array):
    """Returns (init, act) closures for deployment; obs_mask / act_mask are the [n_env, dim] column tables."""
    k, d, q = cfg.dt.context_len, cfg.deploy, cfg.cprtg
    obs_mask = jnp.asarray(obs_mask, jnp.float32)
    act_mask = jnp.asarray(act_mask, jnp.float32)

    def init(params: Params, ep: EpisodeInput, key: jax.Array) -> PolicyState:
        del key
        env = jnp.asarray(ep.env, jnp.int32)
        z = prompt_encoding(networks, params["codecs"], params.get("prompt_encoder", {}), ep.prompt, env,
                            obs_mask[env], act_mask[env])
        f32 = lambda x: jnp.asarray(x, jnp.float32)
        return PolicyState(
            obs=jnp.zeros((k, networks.obs_dim)), actions=jnp.zeros((k, networks.act_dim)), ctg=jnp.zeros(k),
            rtg=jnp.zeros(k), timesteps=jnp.zeros(k, jnp.int32), mask=jnp.zeros(k), z=z, env=env,
            reward_scale=f32(ep.reward_scale), budget=f32(ep.budget), cost_to_go=f32(ep.budget),
            fixed_rtg=f32(ep.target_return), t=jnp.zeros((), jnp.int32),
            rtg_low=None if ep.rtg_low is None else f32(ep.rtg_low),
            rtg_high=None if ep.rtg_high is None else f32(ep.rtg_high),
            beta_end=None if ep.beta_end is None else f32(ep.beta_end))

    def act(params: Params, state: PolicyState, obs: jax.Array, last_cost: jax.Array, key: jax.Array,
            last_reward: jax.Array = 0.0):
        """One step of Algorithm 2. obs [obs_width] (<= padded width), last_cost c_{t-1} (0 at t = 0).
        Returns (action [act_dim] padded, clipped to [-1, 1], new state). `last_reward` is used only by
        cprtg.mode "fixed", whose RTG decreases by the rewards received (OSRL's CDT rollout)."""
        key_rtg, key_act = jax.random.split(key)
        env = state.env
        first = state.t == 0
        ctg_now = state.cost_to_go - jnp.where(first, 0.0, last_cost)
        obs = jnp.zeros(networks.obs_dim).at[: obs.shape[-1]].set(obs) * obs_mask[env]
        s = state.replace(obs=_push(state.obs, obs), actions=_push(state.actions, jnp.zeros(networks.act_dim)),
                          ctg=_push(state.ctg, ctg_now), rtg=_push(state.rtg, jnp.zeros(())),
                          timesteps=_push(state.timesteps, jnp.minimum(state.t, cfg.dt.max_timestep)),
                          mask=_push(state.mask, jnp.ones(())))
        ctg_tok = s.ctg * cfg.dt.cost_scale
        if q.mode == "fixed":
            fixed = state.fixed_rtg - jnp.where(first, 0.0, last_reward)
            rtg_now = fixed * s.reward_scale
        else:
            fixed = state.fixed_rtg
            mean, log_std = networks.cprtg.apply({"params": params["cprtg"]}, ctg_tok, s.rtg, s.obs, s.actions,
                                                 s.mask, s.z, env)
            if q.mode == "deterministic":
                rtg_now = mean[-1]
            else:
                beta = beta_schedule(ctg_now, s.budget, d, s.beta_end)
                rtg_now = gaussian_quantile_rtg(key_rtg, mean[-1], log_std[-1], beta, d.num_rtg_samples)
            if d.clip_rtg_to_support and s.rtg_high is not None:
                t_sup = jnp.minimum(state.t, s.rtg_high.shape[-1] - 1)
                rtg_now = jnp.clip(rtg_now, s.rtg_low[t_sup], s.rtg_high[t_sup])
        s = s.replace(rtg=s.rtg.at[-1].set(rtg_now))
        a_mean, a_log_std, _ = networks.dt.apply({"params": params["dt"]}, ctg_tok, s.rtg, s.obs, s.actions,
                                                 s.timesteps, s.mask, s.z, env, deterministic=True)
        action = a_mean[-1]
        if d.action == "sample":
            action = action + jnp.exp(a_log_std[-1]) * jax.random.normal(key_act, action.shape)
        action = jnp.clip(action, -1.0, 1.0) * act_mask[env]
        s = s.replace(actions=s.actions.at[-1].set(action), cost_to_go=ctg_now, fixed_rtg=fixed, t=state.t + 1)
        return action, s

    return init, act
