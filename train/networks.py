"""Actor, reward critic and cost critic of the behaviour agents, and the running observation normaliser.

Actor: Gaussian with a tanh-bounded mean, `mean = tanh(MLP(obs))`, and a state-independent learned log-std
(clipped to [LOG_STD_MIN, LOG_STD_MAX]). A sampled action is clipped to [-1, 1] before it reaches the env
(tianshou/FSRL's `action_bound_method="clip"`, what DSRL's agents used); PPO's log-probabilities are those
of the unclipped sample. Deterministic acting uses the mean. Critics: MLP -> scalar.
"""

from __future__ import annotations

from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
_ACTIVATIONS = {"tanh": nn.tanh, "relu": nn.relu, "swish": nn.swish}


class MLP(nn.Module):
    hidden_sizes: Sequence[int]
    out_size: int
    activation: str = "tanh"
    out_scale: float = 1.0

    @nn.compact
    def __call__(self, x):
        act = _ACTIVATIONS[self.activation]
        for h in self.hidden_sizes:
            x = act(nn.Dense(h, kernel_init=nn.initializers.orthogonal(2.0 ** 0.5))(x))
        return nn.Dense(self.out_size, kernel_init=nn.initializers.orthogonal(self.out_scale))(x)


@struct.dataclass
class Normaliser:
    """Running mean / variance of observations (parallel Welford). mean, var [obs_size]; count scalar."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array


def normaliser_init(obs_size: int) -> Normaliser:
    return Normaliser(jnp.zeros(obs_size, jnp.float32), jnp.ones(obs_size, jnp.float32),
                      jnp.asarray(1e-4, jnp.float32))


def normaliser_update(norm: Normaliser, obs: jax.Array) -> Normaliser:
    """Folds a batch `obs` [..., obs_size] into the statistics."""
    x = obs.reshape(-1, obs.shape[-1]).astype(jnp.float32)
    n = jnp.asarray(x.shape[0], jnp.float32)
    b_mean, b_var = x.mean(0), x.var(0)
    total = norm.count + n
    delta = b_mean - norm.mean
    mean = norm.mean + delta * n / total
    m2 = norm.var * norm.count + b_var * n + delta ** 2 * norm.count * n / total
    return Normaliser(mean, m2 / total, total)


def normalise(norm: Normaliser, obs: jax.Array, clip: float = 10.0) -> jax.Array:
    return jnp.clip((obs - norm.mean) / jnp.sqrt(norm.var + 1e-8), -clip, clip)


@struct.dataclass
class Networks:
    """init(key) -> params {"actor": {"mean", "log_std"}, "critic_r", "critic_c"}; apply functions."""

    init: Callable = struct.field(pytree_node=False)
    actor: Callable = struct.field(pytree_node=False)  # (actor_params, nobs) -> (mean, log_std)
    critic: Callable = struct.field(pytree_node=False)  # (critic_params, nobs) -> value [...]


def make_networks(obs_size: int, action_size: int, hidden_sizes: Sequence[int] = (128, 128),
                  activation: str = "tanh", init_log_std: float = -0.5) -> Networks:
    """Factory of the actor and the two critics (same MLP shape)."""
    actor_mlp = MLP(tuple(hidden_sizes), action_size, activation, out_scale=0.01)
    critic_mlp = MLP(tuple(hidden_sizes), 1, activation, out_scale=1.0)
    dummy = jnp.zeros((1, obs_size), jnp.float32)

    def init(key):
        k_a, k_r, k_c = jax.random.split(key, 3)
        return {
            "actor": {"mean": actor_mlp.init(k_a, dummy),
                      "log_std": jnp.full((action_size,), init_log_std, jnp.float32)},
            "critic_r": critic_mlp.init(k_r, dummy),
            "critic_c": critic_mlp.init(k_c, dummy),
        }

    def actor(actor_params, nobs):
        mean = jnp.tanh(actor_mlp.apply(actor_params["mean"], nobs))
        log_std = jnp.clip(actor_params["log_std"], LOG_STD_MIN, LOG_STD_MAX)
        return mean, jnp.broadcast_to(log_std, mean.shape)

    def critic(critic_params, nobs):
        return critic_mlp.apply(critic_params, nobs)[..., 0]

    return Networks(init=init, actor=actor, critic=critic)


def gaussian_log_prob(x: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """Log-density of a diagonal Gaussian, summed over the last axis."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z ** 2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    return jnp.sum(log_std + 0.5 * (1.0 + jnp.log(2.0 * jnp.pi)), axis=-1)


def make_inference_fn(networks: Networks, obs_clip: float = 10.0):
    """`policy(actor_params, norm, obs, key, noise) -> action in [-1, 1]`.

    noise: None samples from the policy's own Gaussian; a float sigma >= 0 acts with mean + N(0, sigma^2)
    (0.0 is the deterministic mean). The result is clipped to [-1, 1].
    """

    def policy(actor_params, norm: Normaliser, obs, key, noise=None):
        mean, log_std = networks.actor(actor_params, normalise(norm, obs, obs_clip))
        std = jnp.exp(log_std) if noise is None else noise
        return jnp.clip(mean + std * jax.random.normal(key, mean.shape), -1.0, 1.0)

    return policy


__all__ = ["MLP", "Networks", "Normaliser", "gaussian_entropy", "gaussian_log_prob", "make_inference_fn",
           "make_networks", "normalise", "normaliser_init", "normaliser_update"]
