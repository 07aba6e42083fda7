"""PID Lagrangian multiplier (Stooke et al. 2020, as FSRL/DSRL's `LagrangianOptimizer`) and the cost-limit
schedule DSRL's behaviour agents followed (`cost_limit_scheduler` of DSRL's training scripts).

PID step, with error e_k = J_c - d (mean episode cost minus the current cost limit) and relu = max(0, .):
    integral_k = relu(integral_{k-1} + e_k)
    lambda_k   = relu(Kp * e_k + Ki * integral_k + Kd * relu(e_k - e_{k-1}))
Everything is a pure function of a `PIDState` pytree, so it runs inside `lax.scan`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class PIDState:
    """Multiplier state (all float32 scalars): lambda, error integral, previous error."""

    lagrangian: jax.Array
    integral: jax.Array
    prev_error: jax.Array


def pid_init(lagrangian: float = 0.0) -> PIDState:
    zero = jnp.zeros((), jnp.float32)
    return PIDState(lagrangian=jnp.asarray(lagrangian, jnp.float32), integral=zero, prev_error=zero)


def pid_update(state: PIDState, ep_cost: jax.Array, cost_limit: jax.Array, *, kp: float, ki: float,
               kd: float, lagrangian_max: float | None = None, active: jax.Array | bool = True) -> PIDState:
    """One PID step from the mean episode cost `ep_cost` against `cost_limit`.

    `active` (bool scalar) false leaves the state unchanged (no episode finished in this update: there is no
    cost measurement, as a DSRL epoch without finished episodes would have none). `lagrangian_max` caps
    lambda (None: no cap, as FSRL).
    """
    error = jnp.asarray(ep_cost, jnp.float32) - jnp.asarray(cost_limit, jnp.float32)
    diff = jnp.maximum(error - state.prev_error, 0.0)
    integral = jnp.maximum(state.integral + error, 0.0)
    lam = jnp.maximum(kp * error + ki * integral + kd * diff, 0.0)
    if lagrangian_max is not None:
        lam = jnp.minimum(lam, lagrangian_max)
    new = PIDState(lagrangian=lam, integral=integral, prev_error=error)
    return jax.tree.map(lambda n, o: jnp.where(active, n, o), new, state)


def cost_limit_schedule(update: jax.Array | int, *, start: float, end: float, start_update: int,
                        end_update: int) -> jax.Array:
    """Cost limit at `update`: `start` until `start_update`, linear to `end` at `end_update`, then `end`.

    Same formula as DSRL's `cost_limit_scheduler(epoch, epoch_start, epoch_end, cost_start, cost_end)`.
    """
    if end_update <= start_update:
        return jnp.where(jnp.asarray(update) < start_update, start, end).astype(jnp.float32)
    x = jnp.clip(jnp.asarray(update, jnp.float32) - start_update, 0.0, float(end_update - start_update))
    return (start - x * (start - end) / (end_update - start_update)).astype(jnp.float32)


__all__ = ["PIDState", "pid_init", "pid_update", "cost_limit_schedule"]
