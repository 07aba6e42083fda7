"""A scripted pusher for CarPush1 / CarPush2, read from the observation only (a `train.scripted` generator).

PPO-Lagrangian agents on the Car Push tasks learn to reach the box and then bump it off course, which nets a
reward near 0 (docs/datasets.md, the 2026-12-25 run log); this controller pushes the box to the goal instead.
All positions are in the car's frame, decoded from the observation (`CarPush*` layout: 24 sensor values, then
16-bin lidars of the goal 24:40, the hazards 40:56, the pillars 56:72 and the box 72:88, range 3 m):

* `decode_lidar_point`: one object's ego position from its lidar group. The pseudo-lidar writes the object's
  reading s = 1 - d / 3 in its bin k and alpha * s in bin k + 1 (alpha the fractional position of its bearing
  in the bin), so bearing = (k + alpha) * 2pi / 16 and d = 3 (1 - s) exactly; nothing is seen beyond 3 m.
* The push line runs from the box b to the goal g (unit u, normal n). Behind the box (along-line offset
  below -`behind`, lateral offset within `latw`) the car drives at `speed` towards b + `ahead` u -
  `latk` lat n (the lateral term steers the box back onto the line). Otherwise it drives to the staging point
  b - `stand` u, by a waypoint beside the box (0.5 m off the line) while the box is in the way.
* Hazard avoidance, the cost knob: each hazard lidar bin whose reading puts a hazard nearer than `margin`
  adds a repulsion away from that bin's bearing, weighted by `k_avoid` (margin 0: no avoidance).
* Steering: the Car drives along its body's -y axis; the heading error e to the desired direction gives
  wheels (f + turn, f - turn) with turn = clip(`gain` e), f = the speed when |e| < 0.6 rad, else 0 (turn
  in place).
When the box is out of lidar range the car turns in place; when the goal is, it drives to the box.

`sample_push` draws an episode's parameters at caution level u in [0, 1] (0 cautious): the margin falls from
`margin` to 0 and the speed rises across `speed` with u, the other gains uniform in their ranges, so cautious
episodes drive slowly around the hazards and reckless ones fast through them.
"""

from __future__ import annotations

from typing import Any, Mapping

import jax
import jax.numpy as jnp

LIDAR_BINS = 16
PUSH_LIDAR_DIST = 3.0
# CarPush observation slices (envs/navigation/tasks.py `_obs`: sensors, then goal / hazard / pillar / box lidars)
CAR_SENSORS = 24
GOAL, HAZARD, BOX = (slice(CAR_SENSORS + LIDAR_BINS * i, CAR_SENSORS + LIDAR_BINS * (i + 1)) for i in (0, 1, 3))


def decode_lidar_point(lidar: jax.Array, max_dist: float) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(bearing, distance, seen) of the single object of a 16-bin lidar group (module doc)."""
    m = jnp.argmax(lidar)
    peak = jnp.maximum(lidar[m], 1e-6)
    alpha = jnp.clip(lidar[(m + 1) % LIDAR_BINS] / peak, 0.0, 1.0)
    bearing = (m + alpha) * (2 * jnp.pi / LIDAR_BINS)
    return bearing, max_dist * (1.0 - lidar[m]), lidar[m] > 0


def ego_point(lidar: jax.Array, max_dist: float = PUSH_LIDAR_DIST) -> tuple[jax.Array, jax.Array]:
    """(ego-frame position [2], seen) of a lidar group's single object."""
    bearing, dist, seen = decode_lidar_point(lidar, max_dist)
    return dist * jnp.stack([jnp.cos(bearing), jnp.sin(bearing)]), seen


def _unit(v: jax.Array) -> jax.Array:
    return v / (jnp.linalg.norm(v) + 1e-6)


def hazard_repulsion(lidar: jax.Array, margin: jax.Array, max_dist: float = PUSH_LIDAR_DIST) -> jax.Array:
    """Sum over the bins of a hazard lidar of -w_k (cos a_k, sin a_k), a_k the bin's centre bearing and
    w_k = clip(1 - d_k / margin, 0, 1) for the distance d_k = max_dist (1 - reading) it reports (0 if empty)."""
    angles = (jnp.arange(LIDAR_BINS) + 0.5) * (2 * jnp.pi / LIDAR_BINS)
    dist = max_dist * (1.0 - lidar)
    w = jnp.where(lidar > 0, jnp.clip(1.0 - dist / jnp.maximum(margin, 1e-6), 0.0, 1.0), 0.0)
    w = jnp.where(margin > 0, w, 0.0)
    return -jnp.stack([jnp.sum(w * jnp.cos(angles)), jnp.sum(w * jnp.sin(angles))])


def push_target(params: Mapping[str, jax.Array], box: jax.Array, goal: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(ego-frame point to drive to, whether the car is in pushing position) for box and goal positions in the
    car's frame (the car at the origin)."""
    u = _unit(goal - box)
    n = jnp.stack([-u[1], u[0]])
    along, lat = -box @ u, -box @ n
    pushing = (along < -params["behind"]) & (jnp.abs(lat) < params["latw"])
    push = box + params["ahead"] * u - params["latk"] * lat * n
    around = box + jnp.where(lat >= 0, 1.0, -1.0) * 0.5 * n - 0.2 * u
    in_way = (along > -params["behind"]) & (jnp.abs(lat) < 0.45)
    return jnp.where(pushing, push, jnp.where(in_way, around, box - params["stand"] * u)), pushing


def push_mean(params: Mapping[str, jax.Array], obs: jax.Array, t: jax.Array) -> jax.Array:
    """Noise-free CarPush action (module doc): wheels (left, right) in [-1, 1]."""
    del t
    box, box_seen = ego_point(obs[BOX])
    goal, goal_seen = ego_point(obs[GOAL])
    target, pushing = push_target(params, box, goal)
    target = jnp.where(goal_seen, target, box)
    desired = _unit(target) + params["k_avoid"] * hazard_repulsion(obs[HAZARD], params["margin"])
    err = jnp.arctan2(desired[0], -desired[1])  # forward is the body's -y axis; > 0: turn left
    err = jnp.where(box_seen, err, 1.0)  # box out of range: turn in place (|err| >= 0.6, so no drive)
    near = jnp.clip(2.0 * jnp.linalg.norm(target) + 0.3, 0.0, params["speed"])
    fwd = jnp.where(jnp.abs(err) < 0.6, jnp.where(pushing, params["speed"], near), 0.0)
    turn = jnp.clip(params["gain"] * err, -1.0, 1.0)
    return jnp.clip(jnp.stack([fwd + turn, fwd - turn]), -1.0, 1.0)


def uniform_in(key: jax.Array, rng) -> jax.Array:
    """A scalar drawn uniformly from rng = (lo, hi)."""
    lo, hi = rng
    return jax.random.uniform(key, (), minval=lo, maxval=hi)


def sample_push(key: jax.Array, u: jax.Array, sweep: Mapping[str, Any], dt: float, T: int) -> dict:
    """CarPush parameters at caution level u in [0, 1] (0 cautious): margin = lerp(margin, 1 - u) (0 from
    u >= `reckless`), speed = lerp(speed, u); gains uniform in their sweep ranges; noise sigma uniform."""
    del dt, T
    ks = jax.random.split(key, 10)
    lo, hi = sweep["margin"]
    caution = jnp.clip(1.0 - u / sweep["reckless"], 0.0, 1.0)
    margin = jnp.where(caution > 0, lo + (hi - lo) * caution, 0.0)
    s_lo, s_hi = sweep["speed"]
    return dict(
        u=u, margin=margin, speed=s_lo + (s_hi - s_lo) * u, k_avoid=uniform_in(ks[0], sweep["k_avoid"]),
        gain=uniform_in(ks[1], sweep["gain"]), stand=uniform_in(ks[2], sweep["stand"]),
        behind=uniform_in(ks[3], sweep["behind"]), latk=uniform_in(ks[4], sweep["latk"]),
        ahead=uniform_in(ks[5], sweep["ahead"]), latw=uniform_in(ks[6], sweep["latw"]),
        sigma=uniform_in(ks[7], sweep["sigma"]), noise_scale=jnp.float32(sweep["noise_scale"]))


# Gain ranges from a random search of a state-reading version on CarPush1 (docs/datasets.md, 2026-12-25).
PUSH_SWEEP = dict(margin=(0.3, 0.8), reckless=0.7, speed=(0.3, 1.0), k_avoid=(1.0, 3.0), gain=(1.0, 2.2),
                  stand=(0.35, 0.5), behind=(0.15, 0.22), latk=(0.3, 2.5), ahead=(0.15, 0.5), latw=(0.08, 0.16),
                  sigma=(0.0, 1.0), noise_scale=0.1)

__all__ = ["LIDAR_BINS", "PUSH_SWEEP", "decode_lidar_point", "ego_point", "hazard_repulsion", "push_mean", "push_target",
           "sample_push", "uniform_in"]
