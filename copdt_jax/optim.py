"""Optimisation machinery shared by the training stages: train state, AdamW with warmup, jitted updates.

Every stage is a pure loss `loss_fn(params, frozen, batch, key) -> (loss, metrics)`. From it this module
builds
  * `make_update(loss_fn, optimizer)`: one update `(state, frozen, batch, key) -> (state, metrics)`;
  * `make_scanned_updates(loss_fn, optimizer, sample_fn, num_updates)`: `num_updates` updates in one
    `lax.scan`, each drawing its batch on the device with `sample_fn(data, key)`.
A non-finite loss, gradient or updated parameter leaves the parameters untouched (the update is skipped inside the graph) and is
reported in `metrics["nonfinite"]`, so the host can stop with a clear error and keep the last good checkpoint.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from copdt_jax.config import OptimConfig
from copdt_jax.types import Metrics, Params, PRNGKey

LossFn = Callable[[Params, Any, Any, PRNGKey], tuple[jax.Array, Metrics]]


@struct.dataclass
class TrainState:
    """Parameters being trained, their optimiser state and the update counter."""

    params: Params
    opt_state: optax.OptState
    step: jax.Array

    @classmethod
    def create(cls, params: Params, optimizer: optax.GradientTransformation) -> "TrainState":
        return cls(params=params, opt_state=optimizer.init(params), step=jnp.zeros((), jnp.int32))


def make_optimizer(cfg: OptimConfig) -> optax.GradientTransformation:
    """Global-norm clipping then AdamW with a linear warmup to a constant learning rate (OSRL's CDT)."""
    if cfg.warmup_steps > 0:
        schedule = optax.join_schedules(
            [optax.linear_schedule(cfg.learning_rate / cfg.warmup_steps, cfg.learning_rate, cfg.warmup_steps),
             optax.constant_schedule(cfg.learning_rate)],
            boundaries=[cfg.warmup_steps])
    else:
        schedule = optax.constant_schedule(cfg.learning_rate)
    return optax.chain(
        optax.clip_by_global_norm(cfg.grad_clip),
        optax.adamw(schedule, b1=cfg.b1, b2=cfg.b2, weight_decay=cfg.weight_decay),
    )


def make_multi_optimizer(cfgs: dict[str, OptimConfig]) -> optax.GradientTransformation:
    """One optimiser per top-level key of the parameter dict (e.g. {"dt": ..., "cprtg": ...}), each with its
    own clipping, so that jointly trained components (Algorithm 1's policy loop) stay independent."""
    return optax.multi_transform({k: make_optimizer(c) for k, c in cfgs.items()},
                                 lambda params: {k: k for k in params})


def _tree_where(pred: jax.Array, a, b):
    return jax.tree.map(lambda x, y: jnp.where(pred, x, y), a, b)


def make_update(loss_fn: LossFn, optimizer: optax.GradientTransformation):
    """A pure update `(state, frozen, batch, key) -> (state, metrics)`; jit it (or scan it)."""

    def update(state: TrainState, frozen: Any, batch: Any, key: PRNGKey):
        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, frozen, batch, key)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        finite = jnp.isfinite(loss) & jnp.isfinite(optax.tree.norm(grads)) & jnp.isfinite(optax.tree.norm(params))
        new_state = TrainState(params=params, opt_state=opt_state, step=state.step + 1)
        new_state = _tree_where(finite, new_state, state)  # skip a non-finite update entirely
        metrics = {**metrics, "loss": loss, "grad_norm": optax.tree.norm(grads),
                   "nonfinite": (~finite).astype(jnp.float32)}
        return new_state, metrics

    return update


def make_scanned_updates(loss_fn: LossFn, optimizer: optax.GradientTransformation,
                         sample_fn: Callable[[Any, PRNGKey], Any], num_updates: int):
    """`(state, frozen, data, key) -> (state, metrics)` running `num_updates` updates in one `lax.scan`.

    Batches are drawn on the device by `sample_fn(data, key)`. Returned metrics are means over the scanned
    updates, except "nonfinite", which counts the skipped (non-finite) updates.
    """
    update = make_update(loss_fn, optimizer)

    def run(state: TrainState, frozen: Any, data: Any, key: PRNGKey):
        def body(carry, key_t):
            key_batch, key_loss = jax.random.split(key_t)
            batch = sample_fn(data, key_batch)
            carry, metrics = update(carry, frozen, batch, key_loss)
            return carry, metrics

        state, metrics = jax.lax.scan(body, state, jax.random.split(key, num_updates))
        summary = jax.tree.map(jnp.mean, metrics)
        summary["nonfinite"] = jnp.sum(metrics["nonfinite"])
        return state, summary

    return run
