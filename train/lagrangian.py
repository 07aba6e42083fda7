"""PID Lagrangian multiplier (Stooke et al. 2020, as FSRL/DSRL's `LagrangianOptimizer`) and the cost-limit
schedule DSRL's behaviour agents followed (`cost_limit_scheduler` of DSRL's training scripts).

PID step, with error e_k = J_c - d (mean episode cost minus the current cost limit) and relu = max(0, .):
    integral_k = relu(integral_{k-1} + e_k)                  (<= lambda_max / Ki with a cap, see below)
    lambda_k   = relu(Kp * p_k + Ki * integral_k + Kd * relu(q_k - q_{k-1}))   (<= lambda_max)
where p_k, q_k are the errors of exponentially smoothed costs (Stooke et al.'s alpha_p, alpha_d):
    P_k = a_p P_{k-1} + (1 - a_p) J_c,  p_k = P_k - d;   Q_k = a_d Q_{k-1} + (1 - a_d) J_c,  q_k = Q_k - d
(both start at the first measurement; q_0 = 0). With a_p = a_d = 0 (the default) p_k = q_k = e_k: FSRL's
step. Smoothing matters when few long episodes end per update (locomotion: 10-30 of 1,000 steps), where the
derivative term otherwise turns the noise of J_c into multiplier spikes far below the limit.
A cap lambda_max also clamps the integral at lambda_max / Ki (anti-windup): capping lambda alone let a
CarCircle2 run's integral grow on while lambda sat at the cap, so lambda stayed there after the cost had
fallen to 0 and the agent stood still (updates 140-160 of a probe; with the clamp lambda was 0 by update
140; benchmarks/results/cpu-2core-20261222-probes.jsonl).
Everything is a pure function of a `PIDState` pytree, so it runs inside `lax.scan`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class PIDState:
    """Multiplier state (all float32 scalars): lambda, error integral, previous (smoothed) error q_{k-1},
    the smoothed costs P, Q and whether any measurement has come yet (`measured`, 0 / 1)."""

    lagrangian: jax.Array
    integral: jax.Array
    prev_error: jax.Array
    cost_p: jax.Array
    cost_d: jax.Array
    measured: jax.Array


def pid_init(lagrangian: float = 0.0, ki: float = 0.0) -> PIDState:
    """State before any measurement, with the multiplier at `lagrangian` (>= 0).

    With ki > 0 the integral starts at lagrangian / ki, so Ki * integral carries the value on past the first
    measurement (OmniSafe's PID Lagrangian seeds its integral term with `lagrangian_multiplier_init` alike):
    a run warm-started from a snapshot can take up the multiplier its source run had reached
    (`PPOLagConfig.lagrangian_init`) instead of building it up again from 0. With ki = 0 it lasts only until
    the first measurement.
    """
    if lagrangian < 0 or ki < 0:
        raise ValueError(f"lagrangian_init and pid_ki must be >= 0, got {lagrangian} and {ki}")
    zero = jnp.zeros((), jnp.float32)
    integral = jnp.asarray(lagrangian / ki if ki > 0 else 0.0, jnp.float32)
    return PIDState(lagrangian=jnp.asarray(lagrangian, jnp.float32), integral=integral, prev_error=zero,
                    cost_p=zero, cost_d=zero, measured=zero)


def pid_update(state: PIDState, ep_cost: jax.Array, cost_limit: jax.Array, *, kp: float, ki: float,
               kd: float, p_smoothing: float = 0.0, d_smoothing: float = 0.0, lagrangian_max: float | None = None,
               active: jax.Array | bool = True) -> PIDState:
    """One PID step from the mean episode cost `ep_cost` against `cost_limit` (module doc).

    `p_smoothing` / `d_smoothing` in [0, 1): Stooke et al.'s alpha_p / alpha_d (0: none, FSRL).
    `active` (bool scalar) false leaves the state unchanged (no episode finished in this update: there is no
    cost measurement, as a DSRL epoch without finished episodes would have none). `lagrangian_max` caps
    lambda and the integral's share Ki * integral (None: no cap, as FSRL).
    """
    for name, a in (("p_smoothing", p_smoothing), ("d_smoothing", d_smoothing)):
        if not 0.0 <= a < 1.0:
            raise ValueError(f"{name} (PPOLagConfig.pid_{name}) must be in [0, 1), got {a}")
    cost = jnp.asarray(ep_cost, jnp.float32)
    limit = jnp.asarray(cost_limit, jnp.float32)
    smooth = lambda old, a: jnp.where(state.measured > 0, a * old + (1.0 - a) * cost, cost)
    cost_p, cost_d = smooth(state.cost_p, p_smoothing), smooth(state.cost_d, d_smoothing)
    error, error_d = cost_p - limit, cost_d - limit
    diff = jnp.maximum(error_d - state.prev_error, 0.0)
    integral = jnp.maximum(state.integral + (cost - limit), 0.0)
    if lagrangian_max is not None and ki > 0:
        integral = jnp.minimum(integral, lagrangian_max / ki)
    lam = jnp.maximum(kp * error + ki * integral + kd * diff, 0.0)
    if lagrangian_max is not None:
        lam = jnp.minimum(lam, lagrangian_max)
    new = PIDState(lagrangian=lam, integral=integral, prev_error=error_d, cost_p=cost_p, cost_d=cost_d,
                   measured=jnp.ones((), jnp.float32))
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
