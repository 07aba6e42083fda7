"""Building blocks shared by the CoPDT networks: plain MLPs and environment-specific (stacked) layers.

Environment-specific layers hold their parameters stacked over the `n_env` environments (kernel
[n_env, in, out], bias [n_env, out]) and are called with a SCALAR int environment index:
`EnvDense(...)(x, env)` computes `x @ kernel[env] + bias[env]`. Callers that mix environments vmap over
tasks (each task has one environment), so a module never sees a per-sample environment array.
"""

from __future__ import annotations

from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

Activation = Callable[[jax.Array], jax.Array]

# LeCun-normal per environment: fan-in is the `in` axis of each [in, out] slice, axis 0 is the env batch.
_env_kernel_init = nn.initializers.variance_scaling(
    1.0, "fan_in", "truncated_normal", in_axis=-2, out_axis=-1, batch_axis=(0,))


def _check_scalar_env(env) -> None:
    if jnp.ndim(env) != 0:
        raise ValueError(
            f"env must be a scalar environment index (vmap over tasks instead), got shape {jnp.shape(env)}")


class EnvDense(nn.Module):
    """Dense layer with one (kernel, bias) per environment.

    Attributes:
      n_env: number of environments E.
      features: output width.
    Call: `x [..., in]`, `env` scalar int -> `[..., features]`.
    Params: kernel [E, in, features], bias [E, features].
    """

    n_env: int
    features: int
    kernel_init: Callable = _env_kernel_init

    @nn.compact
    def __call__(self, x: jax.Array, env: jax.Array | int) -> jax.Array:
        _check_scalar_env(env)
        kernel = self.param("kernel", self.kernel_init, (self.n_env, x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.n_env, self.features))
        env = jnp.asarray(env, jnp.int32)
        return x @ kernel[env] + bias[env]


class EnvMLP(nn.Module):
    """MLP made of `EnvDense` layers: hidden layers with `activation`, then a linear output layer.

    Call: `x [..., in]`, `env` scalar int -> `[..., features]`. Params: `layer_0 ... layer_{n}`, each
    {kernel [E, in_i, out_i], bias [E, out_i]}.
    """

    n_env: int
    hidden: Sequence[int]
    features: int
    activation: Activation = nn.relu
    activate_final: bool = False

    @nn.compact
    def __call__(self, x: jax.Array, env: jax.Array | int) -> jax.Array:
        sizes = tuple(self.hidden) + (self.features,)
        for i, width in enumerate(sizes):
            x = EnvDense(self.n_env, width, name=f"layer_{i}")(x, env)
            if i < len(sizes) - 1 or self.activate_final:
                x = self.activation(x)
        return x


class MLP(nn.Module):
    """Shared (not environment-specific) MLP: hidden layers with `activation`, linear output.

    Call: `x [..., in]` -> `[..., features]`. Params: `layer_0 ... layer_{n}` (flax Dense).
    """

    hidden: Sequence[int]
    features: int
    activation: Activation = nn.relu
    activate_final: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        sizes = tuple(self.hidden) + (self.features,)
        for i, width in enumerate(sizes):
            x = nn.Dense(width, name=f"layer_{i}")(x)
            if i < len(sizes) - 1 or self.activate_final:
                x = self.activation(x)
        return x
