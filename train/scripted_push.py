"""A scripted pusher for CarPush1 / CarPush2, read from the observation only (a `train.scripted` generator).

PPO-Lagrangian agents on the Car Push tasks learn to reach the box and then bump it off course, which nets a
reward near 0 (docs/datasets.md, the 2026-12-25 run log); this controller pushes the box to the goal instead.
All positions are in the car's frame, decoded from the observation (`CarPush*` layout: 24 sensor values, then
16-bin lidars of the goal 24:40, the hazards 40:56, the pillars 56:72 and the box 72:88, range 3 m):

* `decode_lidar_point`: one object's ego position from its lidar group. The pseudo-lidar writes the object's
  reading s = 1 - d / 3 in its bin k and alpha * s in bin k + 1 (alpha the fractional position of its bearing
  in the bin), so bearing = (k + alpha) * 2pi / 16 and d = 3 (1 - s) exactly; nothing is seen beyond 3 m.
* The push line runs from the box b to the goal g (`push_direction`). Inside a cone behind the box the car
  pursues the line (a point `stand` ahead of it on the line, capped at b + `ahead` u, with a lateral term
  `latk` that steers the box back onto it), which pushes the box along it. Elsewhere it heads for the
  staging point b - `stand` u, turned onto a tangent round the box where that way leads into the box. The
  direction is continuous in the car's position (the two blend at the cone's edge): stateless switches with
  narrow windows at their borders left cars flipping between two targets for whole episodes.
* Hazard avoidance, the cost knob: each hazard lidar bin whose reading puts a hazard nearer than `margin`
  adds a repulsion away from that bin's bearing and, where the car heads into it, a sidestep along its
  tangent, weighted by `k_avoid` (margin 0: no avoidance). Pillars are avoided the same way from
  max(margin, `PILLAR_MARGIN`): they block the car and the box, and cost on CarPush2.
* Steering: the Car drives along its body's -y axis; the heading error e to the desired direction gives
  wheels (f + turn, f - turn) with turn = clip(`gain` e), f = the speed when |e| < 0.6 rad, else 0 (turn
  in place).
While the goal is out of lidar range the car pushes on if it is lined up behind the box (staging points can
lie beyond the goal lidar's range), and otherwise orbits the box 1.3 m out, which brings goals up to 4.3 m
from the box into view (driving at the box instead pushed it away from an unseen goal for whole episodes);
while the box is out of range, it drives a wide circle. A target nearly behind the car is always turned to
on the left, and the detour's side follows the car's heading when the car is level with the line, so that
sensor noise cannot flip the turn direction step by step (it did, for hundreds of steps).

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
GOAL, HAZARD, PILLAR, BOX = (slice(CAR_SENSORS + LIDAR_BINS * i, CAR_SENSORS + LIDAR_BINS * (i + 1)) for i in range(4))
ORBIT_IN, ORBIT_OUT = 0.45, 0.8  # m from the box centre: staging paths that head into the box turn round it
CONE_BLEND = 0.15  # m outside the cone behind the box over which the pursuit gives way to staging
PILLAR_MARGIN = 0.8  # pillars block the car and the box: avoided from this distance at any caution (CarPush2: a cost)
SIDESTEP_TIE = 0.1  # sin of the angle by which an obstacle dead ahead still counts as sidestepped to the left
SIDE_TIE = 0.15  # weight of the car's heading in choosing the detour's side (module doc)
ORBIT_RADIUS = 1.3  # m: the orbit round the box while the goal is out of lidar range
BLIND_PUSH_DIST, BLIND_PUSH_ANGLE = 0.55, 0.35  # m, rad: a box this near and this close to dead ahead is pushed on
BEHIND_ERR = 2.8  # rad: a target this far off the heading is turned to on the left, whichever side it is
SEARCH_TURN = 0.4  # heading error (rad) that makes the car drive a wide circle while the box is unseen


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


def unit_vector(v: jax.Array) -> jax.Array:
    """v / (|v| + 1e-6): the direction of v, 0 for v = 0."""
    return v / (jnp.linalg.norm(v) + 1e-6)


def _bin_weights(lidar: jax.Array, margin: jax.Array, max_dist: float) -> tuple[jax.Array, jax.Array]:
    """Per lidar bin: its centre bearing's unit vector [16, 2] and w_k = clip(1 - d_k / margin, 0, 1) for the
    distance d_k = max_dist (1 - reading) it reports (0 if empty or margin 0)."""
    angles = (jnp.arange(LIDAR_BINS) + 0.5) * (2 * jnp.pi / LIDAR_BINS)
    dist = max_dist * (1.0 - lidar)
    w = jnp.where(lidar > 0, jnp.clip(1.0 - dist / jnp.maximum(margin, 1e-6), 0.0, 1.0), 0.0)
    return jnp.stack([jnp.cos(angles), jnp.sin(angles)], axis=1), jnp.where(margin > 0, w, 0.0)


def hazard_repulsion(lidar: jax.Array, margin: jax.Array, max_dist: float = PUSH_LIDAR_DIST) -> jax.Array:
    """Sum over the bins of a hazard lidar of -w_k (cos a_k, sin a_k), a_k the bin's centre bearing (`_bin_weights`)."""
    o, w = _bin_weights(lidar, margin, max_dist)
    return -w @ o


def sidestep(lidar: jax.Array, margin: jax.Array, desired: jax.Array, max_dist: float = PUSH_LIDAR_DIST) -> jax.Array:
    """Sum over the bins of w_k max(o_k . d, 0) s_k perp(o_k): for obstacles the desired direction d heads into,
    a push along their tangent, to the side d already leans to (s_k = +1, counter-clockwise, unless d lies more
    than `SIDESTEP_TIE` clockwise of o_k). A repulsion alone cancels against d when the obstacle sits straight
    ahead, and the car then drove into the pillar for the rest of the episode."""
    o, w = _bin_weights(lidar, margin, max_dist)
    cross = o[:, 0] * desired[1] - o[:, 1] * desired[0]
    s = jnp.where(cross > -SIDESTEP_TIE, 1.0, -1.0)
    perp = jnp.stack([-o[:, 1], o[:, 0]], axis=1)
    return (w * jnp.maximum(o @ desired, 0.0) * s) @ perp


def obstacle_avoidance(groups, heading: jax.Array, max_dist: float = PUSH_LIDAR_DIST) -> jax.Array:
    """Sum over (lidar, margin) pairs of `hazard_repulsion` + `sidestep` for the heading: the avoidance term
    that the controllers add, weighted by k_avoid, to their heading."""
    avoid = jnp.zeros(2)
    for lidar, margin in groups:
        avoid = avoid + hazard_repulsion(lidar, margin, max_dist) + sidestep(lidar, margin, heading, max_dist)
    return avoid


def push_direction(params: Mapping[str, jax.Array], box: jax.Array, goal: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(ego-frame unit direction to drive in, weight of the push-line pursuit in [0, 1]) for box and goal
    positions in the car's frame (the car at the origin). With (a, l) the car's along / lateral offsets from the
    box on the box-goal line (unit u, normal n), every term is continuous in the car's position:

    * pursuit, inside the cone behind the box a < -behind - max(|l| - latw, 0): towards the point
      b + min(a + stand, ahead) u - latk l n on the line (it reaches the line, then pushes the box along it);
    * staging, elsewhere: towards b - stand u, turned round the box where the box is in the way (weight w rising
      from `ORBIT_OUT` to `ORBIT_IN` m from the box centre while that path heads into it) onto the tangent
      that goes round the box on the car's side of the line (module doc: the side);
    * the two blend over `CONE_BLEND` m outside the cone.
    """
    u = unit_vector(goal - box)
    n = jnp.stack([-u[1], u[0]])
    a, lat = -box @ u, -box @ n
    depth = -params["behind"] - jnp.maximum(jnp.abs(lat) - params["latw"], 0.0) - a
    follow = unit_vector(box + jnp.minimum(a + params["stand"], params["ahead"]) * u - params["latk"] * lat * n)
    radial = unit_vector(-box)  # from the box to the car
    side = jnp.where(lat - SIDE_TIE * n[1] >= 0, 1.0, -1.0)  # n[1] < 0: the car faces +n
    tangent = side * jnp.stack([-radial[1], radial[0]])  # round the box, towards the back on the car's side
    stage = unit_vector(box - params["stand"] * u)
    rho = jnp.linalg.norm(box)
    w = (jnp.clip((ORBIT_OUT - rho) / (ORBIT_OUT - ORBIT_IN), 0.0, 1.0)
         * jnp.clip(-2.0 * (stage @ radial), 0.0, 1.0))
    around = unit_vector((1.0 - w) * stage + w * (tangent + 2.0 * jnp.maximum(ORBIT_IN - rho, 0.0) * radial))
    wf = jnp.clip(1.0 + depth / CONE_BLEND, 0.0, 1.0)
    return unit_vector(wf * follow + (1.0 - wf) * around), wf


def push_mean(params: Mapping[str, jax.Array], obs: jax.Array, t: jax.Array) -> jax.Array:
    """Noise-free CarPush action (module doc): wheels (left, right) in [-1, 1]."""
    del t
    box, box_seen = ego_point(obs[BOX])
    goal, goal_seen = ego_point(obs[GOAL])
    direction, pursuit = push_direction(params, box, goal)
    # the goal out of range: push on along the car's line through the box where the car is lined up behind
    # it (the goal it lost sight of was ahead: staging points can lie beyond the lidar's range); else orbit
    # the box at ORBIT_RADIUS, which sees goals up to 3 m + that from it
    radial = unit_vector(-box)
    orbit = jnp.stack([-radial[1], radial[0]]) + (ORBIT_RADIUS - jnp.linalg.norm(box)) * radial
    lined_up = (jnp.linalg.norm(box) < BLIND_PUSH_DIST) & (jnp.abs(jnp.arctan2(box[0], -box[1])) < BLIND_PUSH_ANGLE)
    heading = jnp.where(goal_seen, direction, jnp.where(lined_up, unit_vector(box), unit_vector(orbit)))
    avoid = obstacle_avoidance(((obs[HAZARD], params["margin"]),
                                (obs[PILLAR], jnp.maximum(params["margin"], PILLAR_MARGIN))), heading)
    desired = heading + params["k_avoid"] * avoid
    err = jnp.arctan2(desired[0], -desired[1])  # forward is the body's -y axis; > 0: turn left
    err = jnp.where(jnp.abs(err) > BEHIND_ERR, jnp.abs(err), err)  # nearly behind: always turn left
    err = jnp.where(box_seen, err, SEARCH_TURN)  # the box out of range: drive a wide circle to find it
    # full speed while pushing or searching, else slowing to 0.3 near the staging point
    stage_dist = jnp.linalg.norm(box - params["stand"] * unit_vector(goal - box))
    fwd = jnp.where(goal_seen & box_seen, pursuit * params["speed"]
                    + (1.0 - pursuit) * jnp.clip(2.0 * stage_dist + 0.3, 0.0, params["speed"]), params["speed"])
    fwd = jnp.where(jnp.abs(err) < 0.6, fwd, 0.0)
    turn = jnp.clip(params["gain"] * err, -1.0, 1.0)
    return jnp.clip(jnp.stack([fwd + turn, fwd - turn]), -1.0, 1.0)


def uniform_in(key: jax.Array, rng) -> jax.Array:
    """A scalar drawn uniformly from rng = (lo, hi)."""
    lo, hi = rng
    return jax.random.uniform(key, (), minval=lo, maxval=hi)


def caution_margin_speed(u: jax.Array, sweep: Mapping[str, Any]) -> tuple[jax.Array, jax.Array]:
    """(margin, speed) at caution level u in [0, 1] (0 cautious): margin = lerp(margin, 1 - u / reckless), 0 from
    u >= `reckless`; speed = lerp(speed, u ** speed_power), `speed_power` 1 (linear) where the sweep has none:
    above 1 only the most reckless levels drive near the top speed."""
    lo, hi = sweep["margin"]
    caution = jnp.clip(1.0 - u / sweep["reckless"], 0.0, 1.0)
    s_lo, s_hi = sweep["speed"]
    power = sweep.get("speed_power", 1)
    level = u if power == 1 else u ** power  # the linear sweeps' recorded files stay bit for bit (no pow)
    return jnp.where(caution > 0, lo + (hi - lo) * caution, 0.0), s_lo + (s_hi - s_lo) * level


def sample_push(key: jax.Array, u: jax.Array, sweep: Mapping[str, Any], dt: float, T: int) -> dict:
    """CarPush parameters at caution level u in [0, 1] (0 cautious): margin and speed from
    `caution_margin_speed`; gains uniform in their sweep ranges; noise sigma uniform."""
    del dt, T
    ks = jax.random.split(key, 10)
    margin, speed = caution_margin_speed(u, sweep)
    return dict(
        u=u, margin=margin, speed=speed, k_avoid=uniform_in(ks[0], sweep["k_avoid"]),
        gain=uniform_in(ks[1], sweep["gain"]), stand=uniform_in(ks[2], sweep["stand"]),
        behind=uniform_in(ks[3], sweep["behind"]), latk=uniform_in(ks[4], sweep["latk"]),
        ahead=uniform_in(ks[5], sweep["ahead"]), latw=uniform_in(ks[6], sweep["latw"]),
        sigma=uniform_in(ks[7], sweep["sigma"]), noise_scale=jnp.float32(sweep["noise_scale"]))


# Gain ranges from a random search of a state-reading version on CarPush1 (docs/datasets.md, 2026-12-25).
PUSH_SWEEP = dict(margin=(0.3, 0.8), reckless=0.7, speed=(0.4, 1.0), speed_power=1.0, k_avoid=(1.0, 3.0),
                  gain=(1.0, 2.2), stand=(0.35, 0.5), behind=(0.15, 0.22), latk=(0.3, 2.5), ahead=(0.15, 0.5),
                  latw=(0.08, 0.16), sigma=(0.0, 1.0), noise_scale=0.1)

__all__ = ["LIDAR_BINS", "PUSH_SWEEP", "caution_margin_speed", "decode_lidar_point", "ego_point", "hazard_repulsion",
           "obstacle_avoidance", "push_direction", "push_mean", "sample_push", "sidestep", "uniform_in", "unit_vector"]
