"""Low-rank adaptation (LoRA, Hu et al. 2022) of any parameter tree, for CoPDT's few-shot transfer (paper
Sec. 5.3, Fig. 4 (b)-(c), App. F.7 and F.12: rank r, alpha = 2r).

A kernel W [..., d_in, d_out] selected by `LoRAConfig.targets` gets factors a [..., d_in, r] and
b [..., r, d_out]; the adapted kernel is

    W' = W + (alpha / r) a @ b                                   (leading axes, e.g. per-environment heads, batched)

with b = 0 at initialisation (W' = W: fine-tuning starts at the pretrained model) and a ~ U(+-1/sqrt(d_in))
(PEFT's default). Nothing about the networks changes: `merge(params, adapters, cfg)` returns an ordinary
parameter tree, so the same `apply` functions (and jitted losses) run on it, and `adapt_loss` turns any loss
`loss(params, frozen, batch, key)` into one over the adapters alone with the pretrained tree passed (traced,
not baked in) through `frozen[BASE_KEY]`.

    adapters = init_adapters(key, params, cfg)        # same nesting as params, only the targeted kernels
    loss_lora = adapt_loss(loss, cfg)                 # (adapters, {**frozen, BASE_KEY: params}, batch, key)
    tuned = merge(params, adapters, cfg)              # a plain parameter tree for deployment
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import traverse_util

from copdt_jax.types import Params, PRNGKey

BASE_KEY = "lora_base"
# The DT's transformer (attention in/out projections and MLP) and the CPRTG generator's MLP, as paths inside the
# policy stage's {"dt": ..., "cprtg": ...} tree.
DEFAULT_TARGETS = r"(dt/block_\d+/(attn/(qkv|out)|mlp_in|mlp_out)|cprtg/mlp/layer_\d+)/kernel"


@dataclasses.dataclass(frozen=True)
class LoRAConfig:
    """rank r; alpha (None: 2r, the paper's choice); targets: a regular expression matched in full against the
    "/"-joined path of each kernel (ndim >= 2) of the adapted tree."""

    rank: int = 8
    alpha: float | None = None
    targets: str = DEFAULT_TARGETS

    def __post_init__(self):
        if self.rank < 1:
            raise ValueError(f"LoRAConfig.rank must be >= 1, got {self.rank}")
        try:
            re.compile(self.targets)
        except re.error as e:
            raise ValueError(f"LoRAConfig.targets is not a regular expression: {self.targets!r} ({e})") from None

    @property
    def scale(self) -> float:
        return (2.0 * self.rank if self.alpha is None else float(self.alpha)) / self.rank


def _targeted(params: Params, cfg: LoRAConfig) -> dict[tuple, jax.Array]:
    pattern = re.compile(cfg.targets)
    flat = traverse_util.flatten_dict(params)
    return {p: w for p, w in flat.items() if jnp.ndim(w) >= 2 and pattern.fullmatch("/".join(map(str, p)))}


def init_adapters(key: PRNGKey, params: Params, cfg: LoRAConfig) -> Params:
    """Factors {"a", "b"} for every targeted kernel, nested like `params`. ValueError if nothing matches."""
    hits = _targeted(params, cfg)
    if not hits:
        raise ValueError(f"LoRA targets {cfg.targets!r} match no kernel of the parameter tree")
    out = {}
    for i, (path, w) in enumerate(sorted(hits.items())):
        *lead, d_in, d_out = w.shape
        bound = 1.0 / jnp.sqrt(d_in)
        a = jax.random.uniform(jax.random.fold_in(key, i), (*lead, d_in, cfg.rank), jnp.float32, -bound, bound)
        out[path] = {"a": a, "b": jnp.zeros((*lead, cfg.rank, d_out), jnp.float32)}
    return traverse_util.unflatten_dict(out)


def merge(params: Params, adapters: Params, cfg: LoRAConfig) -> Params:
    """params with W + scale * a @ b at every adapted kernel (the other leaves are returned as they are)."""
    flat = traverse_util.flatten_dict(params)
    factors = traverse_util.flatten_dict(adapters)
    for path in {p[:-1] for p in factors}:
        if path not in flat:
            raise ValueError(f"adapter {'/'.join(map(str, path))} has no kernel in the parameter tree")
        w = flat[path]
        delta = jnp.matmul(factors[path + ("a",)], factors[path + ("b",)]) * cfg.scale
        flat[path] = (w + delta).astype(w.dtype)
    return traverse_util.unflatten_dict(flat)


def adapt_loss(loss_fn: Callable, cfg: LoRAConfig) -> Callable:
    """`loss_fn(params, frozen, batch, key)` as a loss of the adapters: the pretrained tree is frozen[BASE_KEY]."""

    def loss(adapters: Params, frozen: dict[str, Any], batch: Any, key: PRNGKey):
        return loss_fn(merge(frozen[BASE_KEY], adapters, cfg), frozen, batch, key)

    return loss


def count(tree: Params) -> int:
    """Number of scalars in a tree (trainable-parameter counts of FFT vs LoRA)."""
    return int(sum(x.size for x in jax.tree.leaves(tree)))


__all__ = ["BASE_KEY", "DEFAULT_TARGETS", "LoRAConfig", "adapt_loss", "count", "init_adapters", "merge"]
