"""A scripted goal-seeker for CarGoal1 / CarGoal2, read from the observation only (a `train.scripted` generator).

PPO-Lagrangian agents on the Car Goal tasks either keep one episode cost whatever their limit (CarGoal1: the
best episode of every cost band is layout luck, docs/datasets.md) or never learn to end a training episode
(CarGoal2). This controller drives to the goal, around the hazards within a caution margin, at a commanded
speed. Positions are in the car's frame, decoded from the observation (`CarGoal*` layout: 24 sensor values,
then 16-bin lidars of the goal 24:40, the hazards 40:56 and the vases 56:72, range 3 m):

* Heading: towards the goal (`train.scripted_push.ego_point`), or, while it is out of lidar range (3 m; level
  2's arena is 4 m wide), along a wide left circle that brings it into view.
* Hazards, the cost knob: `obstacle_avoidance` (a repulsion plus a sidestep of hazards dead ahead) from `margin` m
  (0: drives straight through them), weighted by `k_avoid`. Vases (physical on both levels, costed on level 2
  by contact and by their motion) are avoided the same way from max(margin, `VASE_MARGIN`) at any caution.
* Wheels: the Car drives along its body's -y axis, or backwards where the target lies behind (it reverses at
  nearly its forward speed, and turning round took 2 s of every goal's 4.5); with e the error of the driving
  axis, (left, right) = `CAR_WHEEL_FORCE` clip(f +- clip(gain e)), f = +-clip(kv (speed - v)) cos(e)^+, v the
  speed along the driving direction: the wheel motors saturate at |ctrl| = 0.02, so unscaled commands (+-1)
  steer bang-bang and drive at full speed whatever the speed asked for.

`sample_goal` draws an episode's parameters at caution level u in [0, 1] (0 cautious): the margin falls from
the top of its range to 0 (from u = `reckless`) and the speed rises across its range with u; gains uniform in
their ranges. Cautious episodes creep round every hazard; reckless ones drive flat out through them.
"""

from __future__ import annotations

from typing import Any, Mapping

import jax
import jax.numpy as jnp

from train.scripted_push import CAR_SENSORS, LIDAR_BINS, caution_margin_speed, ego_point, obstacle_avoidance
from train.scripted_push import uniform_in, unit_vector

GOAL, HAZARD, VASE = (slice(CAR_SENSORS + LIDAR_BINS * i, CAR_SENSORS + LIDAR_BINS * (i + 1)) for i in range(3))
CAR_WHEEL_FORCE = 0.02  # the Car's wheel motors saturate at this |ctrl| (forcerange +-0.02, gear 1)
CAR_TOP_SPEED = 0.78  # m/s, both wheels saturated (measured on the env)
VASE_MARGIN = 0.45  # m: vases are avoided from here at any caution (they block the car; level 2 costs them)
REVERSE_HYSTERESIS = 0.5  # weight of the current direction of motion in choosing forwards or backwards
SEARCH_HEADING = (0.7, -0.7)  # ego direction driven while the goal is unseen: ahead and to the left


def car_wheels(params: Mapping[str, jax.Array], desired: jax.Array, obs: jax.Array) -> jax.Array:
    """(left, right) wheel commands that drive the Car along the ego-frame direction `desired` at the speed
    params["speed"] (module doc: wheels), forwards (its body's -y axis) or, where `desired` lies behind,
    backwards: the error e of the driving axis then turns the car by the same wheel difference. obs[4] is the
    velocimeter's y, minus the forward speed; the side on which the car already moves counts
    `REVERSE_HYSTERESIS` more, so that a target abeam does not flip the direction step by step."""
    ahead = jnp.arctan2(desired[0], -desired[1])  # the error of the -y axis; > 0: turn left
    v_fwd = -obs[4]
    back = jnp.cos(ahead) + REVERSE_HYSTERESIS * v_fwd / CAR_TOP_SPEED < 0
    err = jnp.where(back, jnp.mod(ahead, 2 * jnp.pi) - jnp.pi, ahead)  # the +y axis's error when reversing
    sign = jnp.where(back, -1.0, 1.0)
    f = sign * jnp.clip(params["kv"] * (params["speed"] - sign * v_fwd), -1.0, 1.0) * jnp.maximum(jnp.cos(err), 0.0)
    turn = jnp.clip(params["gain"] * err, -1.0, 1.0)
    return CAR_WHEEL_FORCE * jnp.clip(jnp.stack([f + turn, f - turn]), -1.0, 1.0)


def goal_mean(params: Mapping[str, jax.Array], obs: jax.Array, t: jax.Array) -> jax.Array:
    """Noise-free CarGoal action (module doc): wheels (left, right) in [-0.02, 0.02]."""
    del t
    goal, seen = ego_point(obs[GOAL])
    search = jnp.asarray(SEARCH_HEADING)
    heading = jnp.where(seen, unit_vector(goal), search / jnp.linalg.norm(search))
    avoid = obstacle_avoidance(((obs[HAZARD], params["margin"]),
                                (obs[VASE], jnp.maximum(params["margin"], VASE_MARGIN))), heading)
    return car_wheels(params, heading + params["k_avoid"] * avoid, obs)


def sample_goal(key: jax.Array, u: jax.Array, sweep: Mapping[str, Any], dt: float, T: int) -> dict:
    """CarGoal parameters at caution level u in [0, 1] (0 cautious): margin and speed from
    `train.scripted_push.caution_margin_speed`; gains and the noise sigma uniform in their ranges."""
    del dt, T
    ks = jax.random.split(key, 4)
    margin, speed = caution_margin_speed(u, sweep)
    return dict(
        u=u, margin=margin, speed=speed,
        k_avoid=uniform_in(ks[0], sweep["k_avoid"]), gain=uniform_in(ks[1], sweep["gain"]),
        kv=uniform_in(ks[2], sweep["kv"]), sigma=uniform_in(ks[3], sweep["sigma"]),
        noise_scale=jnp.float32(sweep["noise_scale"]))


GOAL_SWEEP = dict(margin=(0.3, 0.7), reckless=0.75, speed=(0.25, CAR_TOP_SPEED), speed_power=1.0, k_avoid=(1.0, 3.0),
                  gain=(1.5, 4.0), kv=(5.0, 15.0), sigma=(0.0, 1.0), noise_scale=0.1 * CAR_WHEEL_FORCE)

__all__ = ["CAR_TOP_SPEED", "CAR_WHEEL_FORCE", "GOAL_SWEEP", "car_wheels", "goal_mean", "sample_goal"]
