"""The three CoPDT training stages of Algorithm 1 as pure, jitted multi-update functions.

    stage = make_codec_stage(networks, cfg, bank)        # Eq. 3 + Eq. 4, every environment each update
    stage = make_prompt_stage(networks, cfg, bank)       # Eq. 6 through Eq. 5, every task each update
    stage = make_policy_stage(networks, cfg, bank)       # Eq. 12 (DT) + Eq. 29 (CPRTG), every task
    state = stage.init(params)                           # TrainState over the stage's trainable params
    state, metrics = stage.run(state, frozen, bank, key) # cfg.updates_per_call updates in one lax.scan

`frozen` holds the upstream components (codecs for the prompt stage; codecs, p_e and the precomputed
per-trajectory prompt encodings for the policy stage); it is an argument, so it is traced, not baked in.
Each stage also exposes `update(state, frozen, batch, key)`, a single jitted update on a given batch.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax

from copdt_jax import lora, losses
from copdt_jax.config import CoPDTConfig
from copdt_jax.dataset import (TrajectoryBank, cost_sample_weights, prompt_from_trajectory, sample_env_transitions,
                               sample_task_batch)
from copdt_jax.lora import LoRAConfig
from copdt_jax.networks import CoPDTNetworks, prompt_encoding
from copdt_jax.optim import TrainState, make_multi_optimizer, make_optimizer, make_scanned_updates, make_update
from copdt_jax.types import Params, TaskBatch

STAGES = ("codecs", "prompt", "policy")


@dataclasses.dataclass(frozen=True)
class Stage:
    """One training stage: which params it trains, its optimiser and its jitted update functions."""

    name: str
    trainable: tuple[str, ...]
    optimizer: optax.GradientTransformation
    loss: Callable  # (params, frozen, batch, key) -> (loss, metrics)
    run: Callable  # jitted (state, frozen, bank, key) -> (state, metrics), updates_per_call updates
    update: Callable  # jitted (state, frozen, batch, key) -> (state, metrics)
    sample: Callable  # (bank, key) -> batch
    steps: int  # total updates of the stage (config)
    updates_per_call: int  # updates per `run` call (its lax.scan length)

    def init(self, params: dict[str, Params]) -> TrainState:
        return TrainState.create({k: params[k] for k in self.trainable}, self.optimizer)


def _mean_over_tasks(per_task_loss, params, frozen, batch: TaskBatch, key):
    """vmaps a one-task loss over the leading task axis of `batch` and averages loss and metrics."""
    keys = jax.random.split(key, batch.env.shape[0])
    loss, metrics = jax.vmap(per_task_loss, in_axes=(None, None, 0, 0))(params, frozen, batch, keys)
    return jnp.mean(loss), jax.tree.map(jnp.mean, metrics)


def _build(name, trainable, optimizer, loss, sample, steps, updates_per_call) -> Stage:
    return Stage(name=name, trainable=trainable, optimizer=optimizer, loss=loss,
                 run=jax.jit(make_scanned_updates(loss, optimizer, sample, updates_per_call)),
                 update=jax.jit(make_update(loss, optimizer)), sample=sample, steps=steps,
                 updates_per_call=updates_per_call)


def make_codec_stage(networks: CoPDTNetworks, cfg: CoPDTConfig, bank: TrajectoryBank) -> Stage:
    """Eq. 3 + Eq. 4 for every environment each update (Algorithm 1, first loop).

    Environments own disjoint slices of the stacked codec params, so the losses are summed (each
    environment's gradient is its own loss's gradient).
    """
    obs_mask, act_mask = bank.obs_mask, bank.act_mask
    one_env = functools.partial(losses.codec_loss, networks=networks, obs_mask=obs_mask, act_mask=act_mask)

    def sample(bank, key):
        tr, env = sample_env_transitions(bank, key, cfg.codec.batch_size)
        return TaskBatch(task=env, env=env, reward_scale=jnp.ones(env.shape, jnp.float32), transitions=tr)

    def loss(params, frozen, batch, key):
        del frozen
        keys = jax.random.split(key, batch.env.shape[0])
        per_env = lambda b, k: one_env(params["codecs"], b, k)
        l, metrics = jax.vmap(per_env)(batch, keys)
        return jnp.sum(l), jax.tree.map(jnp.mean, metrics)

    return _build("codecs", ("codecs",), make_optimizer(cfg.codec.optim), loss, sample, cfg.codec.steps,
                  cfg.updates_per_call)


def make_prompt_stage(networks: CoPDTNetworks, cfg: CoPDTConfig, bank: TrajectoryBank) -> Stage:
    """Eq. 6 through Eq. 5 for every task each update (Algorithm 1, second loop); codecs frozen."""
    p = cfg.prompt
    one_task = functools.partial(losses.prompt_loss, networks=networks, obs_mask=bank.obs_mask,
                                 act_mask=bank.act_mask)

    def sample(bank, key):
        return sample_task_batch(bank, key, p.batch_size, transitions=True, prompt_len=p.prompt_len,
                                 prompts_per_task=p.prompts_per_task)

    def loss(params, frozen, batch, key):
        return _mean_over_tasks(lambda pr, fr, b, k: one_task(pr, b, k, frozen=fr), params, frozen, batch, key)

    return _build("prompt", ("prompt_encoder", "prompt_decoders"), make_optimizer(p.optim), loss, sample,
                  p.steps, cfg.updates_per_call)


def make_policy_stage(networks: CoPDTNetworks, cfg: CoPDTConfig, bank: TrajectoryBank) -> Stage:
    """Eq. 12 (DT) and Eq. 29 (CPRTG) for every task each update (Algorithm 1, third loop).

    The prompt encoding of each batch item is that of a random trajectory of its task (tau* drawn from the
    task's data), looked up in `frozen["traj_z"]` [N_traj, z_dim] (see `encode_trajectories`). The two
    components have separate optimisers (their own clipping); with cprtg.mode "fixed" only the DT trains.
    Windows come from trajectories drawn as dt.traj_sampling says ("cost": OSRL CDT's max(0, limit - cost
    return) weights, `dataset.cost_sample_weights`, fixed here from `bank`; "uniform": the bank's own).
    """
    d = cfg.dt
    weights = jnp.asarray(cost_sample_weights(bank, d.cost_sample_limit)) if d.traj_sampling == "cost" else None
    kw = dict(networks=networks, cost_scale=d.cost_scale, obs_mask=bank.obs_mask, act_mask=bank.act_mask)
    dt_one = functools.partial(losses.dt_loss, lambda_h=d.lambda_h, lambda_c=d.lambda_c, **kw)
    cprtg_one = functools.partial(losses.cprtg_nll, **kw)
    with_cprtg = cfg.cprtg.mode != "fixed"
    trainable = ("dt", "cprtg") if with_cprtg else ("dt",)

    def sample(bank, key):
        key_w, key_z = jax.random.split(key)
        if weights is not None:
            bank = bank.replace(traj_weight=weights)
        batch = sample_task_batch(bank, key_w, d.batch_size, context_len=d.context_len)
        u = jax.random.uniform(key_z, (bank.num_tasks, d.batch_size))
        traj = bank.task_traj_start[:, None] + jnp.minimum(
            (u * bank.task_traj_count[:, None]).astype(jnp.int32), bank.task_traj_count[:, None] - 1)
        return batch, traj

    def loss(params, frozen, batch_and_traj, key):
        batch, traj = batch_and_traj
        batch = batch.replace(z=jax.tree.map(lambda x: x[traj], frozen["traj_z"]))
        key_dt, key_q = jax.random.split(key)
        l_dt, m_dt = _mean_over_tasks(lambda pr, fr, b, k: dt_one(pr["dt"], b, k, frozen=fr),
                                      params, frozen, batch, key_dt)
        if not with_cprtg:
            return l_dt, m_dt
        l_q, m_q = _mean_over_tasks(lambda pr, fr, b, k: cprtg_one(pr["cprtg"], b, k, frozen=fr),
                                    params, frozen, batch, key_q)
        return l_dt + l_q, {**m_dt, **m_q}

    optimizer = make_multi_optimizer({k: d.optim for k in trainable})
    return _build("policy", trainable, optimizer, loss, sample, d.steps, cfg.updates_per_call)


def encode_trajectories(networks: CoPDTNetworks, params: dict[str, Params], bank: TrajectoryBank,
                        prompt_len: int, chunk: int = 256) -> jax.Array:
    """z = p_e(tau) (Eq. 5) of every trajectory's first `prompt_len` steps -> [N_traj, z_dim] (jitted, chunked);
    in prompt mode "segment" (Prompt-CDT) each trajectory's first K steps, a `Prompts` with leaves [N_traj, K, ...]."""
    n = int(bank.traj_start.shape[0])
    pad = (-n) % chunk
    ids = jnp.concatenate([jnp.arange(n), jnp.zeros(pad, jnp.int32)]).reshape(-1, chunk)

    @jax.jit
    def run(codecs, encoder, bank, ids):
        def one(traj):
            prompt = prompt_from_trajectory(bank, traj, prompt_len)
            env = bank.task_env[bank.traj_task[traj]]
            return prompt_encoding(networks, codecs, encoder, prompt, env, bank.obs_mask[env], bank.act_mask[env])
        return jax.lax.map(jax.vmap(one), ids)

    z = run(params["codecs"], params.get("prompt_encoder", {}), bank, ids)
    return jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:])[:n], z)


def adapt_stage(stage: Stage, lora_cfg: LoRAConfig) -> Stage:
    """`stage` training LoRA adapters (`copdt_jax.lora`) of its trainable components instead of the components:
    `init` takes the adapter tree ({component: adapters}, one entry per `stage.trainable`, possibly empty) and
    `frozen` must hold the pretrained components under `lora.BASE_KEY`. The loss, sampler, optimiser (keyed by
    component, so it applies to the adapters as it did to the components) and step counts are the stage's own
    (paper Sec. 5.3: the same objective, fewer trainable parameters)."""
    return _build(stage.name, stage.trainable, stage.optimizer, lora.adapt_loss(stage.loss, lora_cfg),
                  stage.sample, stage.steps, stage.updates_per_call)


def make_stage(name: str, networks: CoPDTNetworks, cfg: CoPDTConfig, bank: TrajectoryBank) -> Stage:
    """The stage called `name` (one of STAGES)."""
    builders = {"codecs": make_codec_stage, "prompt": make_prompt_stage, "policy": make_policy_stage}
    if name not in builders:
        raise ValueError(f"unknown stage {name!r}; choose from {list(builders)}")
    return builders[name](networks, cfg, bank)


def frozen_inputs(name: str, params: dict[str, Params], traj_z: jax.Array | None = None) -> dict[str, Any]:
    """The upstream components a stage reads but does not train."""
    if name == "codecs":
        return {}
    if name == "prompt":
        return {"codecs": params["codecs"]}
    if traj_z is None:
        raise ValueError("the policy stage needs the per-trajectory prompt encodings (encode_trajectories)")
    return {"codecs": params["codecs"], "prompt_encoder": params.get("prompt_encoder", {}), "traj_z": traj_z}
