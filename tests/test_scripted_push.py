"""The scripted Car pusher (train.scripted_push): lidar decoding against the pseudo-lidar and the simulator,
hand-computed targets and wheel commands, the sweep, and a closed loop on CarPush1."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from train import scripted
from train import scripted_push as sp
from _car_obs import car_obs, rot

PARAMS = dict(behind=0.2, latw=0.12, ahead=0.3, latk=1.0, stand=0.4, speed=0.8, gain=2.0, k_avoid=2.0,
              margin=0.0)


def _push_obs(objects, agent=(0.0, 0.0), yaw=0.0):
    """A CarPush observation (`_car_obs.car_obs`, at rest): lidars of goal, hazards, pillars, box."""
    return car_obs(objects, ("goal", "hazard", "pillar", "box"), agent, yaw)


@pytest.mark.parametrize("point,agent,yaw", [((1.2, -0.4), (0.0, 0.0), 0.3), ((-0.7, 0.9), (0.2, -0.1), 2.9),
                                             ((0.3, -1.5), (-0.5, 0.4), -1.7), ((2.0, 0.0), (0.0, 0.0), 0.0)])
def test_ego_point_inverts_the_pseudo_lidar(point, agent, yaw):
    obs = _push_obs({"box": [point]}, agent, yaw)
    ego, seen = sp.ego_point(obs[sp.BOX])
    want = rot(yaw)[:2, :2].T @ (np.asarray(point) - np.asarray(agent))
    assert bool(seen)
    np.testing.assert_allclose(ego, want, atol=1e-4)
    far = _push_obs({"box": [(3.5, 0.0)]})
    assert not bool(sp.ego_point(far[sp.BOX])[1])  # beyond the 3 m range: nothing seen


def test_push_direction_and_wheels_by_hand():
    p = {k: jnp.float32(v) for k, v in PARAMS.items()}
    # The car (forward = body -y) 1 m behind the box on the box-goal line (u = (0, -1), n = (1, 0)): deep in the
    # cone, pure pursuit of the line (the point stand ahead of the car), straight on at full speed.
    direction, pursuit = sp.push_direction(p, jnp.array([0.0, -1.0]), jnp.array([0.0, -2.0]))
    np.testing.assert_allclose([*direction, pursuit], [0.0, -1.0, 1.0], atol=1e-6)
    obs = _push_obs({"box": [(0.0, -1.0)], "goal": [(0.0, -2.0)]})
    np.testing.assert_allclose(sp.push_mean(p, obs, jnp.int32(0)), [0.8, 0.8], atol=1e-4)
    # In contact (a = -0.25, l = -0.05; at the cone's tip): the pursuit point is capped at box + ahead u, and
    # latk corrects the offset: box + ahead u - latk l n = (0.1, -0.4).
    direction, pursuit = sp.push_direction(p, jnp.array([0.05, -0.25]), jnp.array([0.05, -2.0]))
    np.testing.assert_allclose([*direction, pursuit], [*(np.array([0.1, -0.4]) / np.hypot(0.1, 0.4)), 1.0],
                               atol=1e-6)
    # Behind but 2 m to the side (1.08 m outside the cone): straight to the staging point box - stand u.
    direction, pursuit = sp.push_direction(p, jnp.array([2.0, -1.0]), jnp.array([2.0, -2.0]))
    np.testing.assert_allclose([*direction, pursuit], [*(np.array([2.0, -0.6]) / np.hypot(2.0, 0.6)), 0.0],
                               atol=1e-6)
    # Between the box (0.6 m behind the car) and the goal: the staging point lies through the box, so at
    # w = (0.8 - 0.6) / 0.35 = 4/7 the direction turns onto the tangent round it, on the +n side (l = 0 and
    # the car faces neither side): unit(3/7 (0, 1) + 4/7 (1, 0)) = (0.8, 0.6).
    direction, pursuit = sp.push_direction(p, jnp.array([0.0, 0.6]), jnp.array([0.0, -1.0]))
    np.testing.assert_allclose([*direction, pursuit], [0.8, 0.6, 0.0], atol=1e-6)
    # That is 127 deg off the car's heading, towards its body +x: no drive, a full turn in place, wheels
    # (f + turn, f - turn) = (1, -1) (the sign that turns the Car towards a positive error, found on the env).
    obs = _push_obs({"box": [(0.0, 0.6)], "goal": [(0.0, -1.0)]})
    np.testing.assert_allclose(sp.push_mean(p, obs, jnp.int32(0)), [1.0, -1.0], atol=1e-4)
    # The same, the line along -x (u = (-1, 0), n = (0, -1)) and the car facing +n: it goes round on the side
    # it faces: unit(3/7 (1, 0) + 4/7 (0, -1)) = (0.6, -0.8).
    direction, _ = sp.push_direction(p, jnp.array([0.6, 0.0]), jnp.array([-1.0, 0.0]))
    np.testing.assert_allclose(direction, [0.6, -0.8], atol=1e-6)
    # A target nearly behind the car is turned to on the left (error > 0, wheels (1, -1)) from either side.
    for x in (0.05, -0.05):  # directions unit(+-0.1, 0.4): errors +-2.90 rad, beyond BEHIND_ERR
        obs = _push_obs({"box": [(x, 1.0)], "goal": [(x, 2.0)]})
        np.testing.assert_allclose(sp.push_mean(p, obs, jnp.int32(0)), [1.0, -1.0], atol=1e-4)
    # The goal out of lidar range: orbit the box ORBIT_RADIUS (1.3 m) out; the box that far ahead gives the
    # tangent (-1, 0), an error of -pi/2: a full turn in place the other way.
    obs = _push_obs({"box": [(0.0, -sp.ORBIT_RADIUS)], "goal": [(0.0, -4.5)]})
    np.testing.assert_allclose(sp.push_mean(p, obs, jnp.int32(0)), [-1.0, 1.0], atol=1e-4)
    # The goal out of range but the car lined up behind the box (0.4 m dead ahead): push on at full speed.
    obs = _push_obs({"box": [(0.0, -0.4)], "goal": [(0.0, -3.5)]})
    np.testing.assert_allclose(sp.push_mean(p, obs, jnp.int32(0)), [0.8, 0.8], atol=1e-4)
    # The box out of range: a wide circle, error SEARCH_TURN = 0.4: f = 0.8, turn = 2 x 0.4, clipped.
    obs = _push_obs({"box": [(0.0, -3.5)], "goal": [(0.0, -1.0)]})
    np.testing.assert_allclose(sp.push_mean(p, obs, jnp.int32(0)), [1.0, 0.0], atol=1e-4)


def test_push_direction_is_continuous_off_the_side_switch():
    """No dead band: over a 5 mm grid of car positions round the box (2.4 m square), neighbouring directions
    differ by little (under 0.15 rad; 0.09 measured), except where the detour's side switches (the line ahead of
    the box) and where the box itself stands."""
    p = {k: jnp.float32(v) for k, v in PARAMS.items()}
    xs = np.arange(-1.2, 1.2, 0.005, dtype=np.float32)
    car = np.stack(np.meshgrid(xs, xs, indexing="ij"), axis=-1).reshape(-1, 2)  # relative to the box
    f = jax.jit(jax.vmap(lambda b, g: sp.push_direction(p, b, g)[0]))
    for angle in (0.0, 2.0):  # the goal 1.5 m from the box in two directions
        u = np.array([np.cos(angle), np.sin(angle)], np.float32)
        n = np.array([-u[1], u[0]])
        d = np.asarray(f(-car, 1.5 * u - car)).reshape(len(xs), len(xs), 2)  # box and goal in the car's frame
        lat = (car @ n).reshape(len(xs), len(xs))
        near_switch = np.abs(lat - sp.SIDE_TIE * n[1]) < 0.02
        # where the car cannot be: within the box's half-diagonal (0.18) plus the car's half-width of its centre
        near_centre = (np.linalg.norm(car, axis=1) < 0.3).reshape(len(xs), len(xs))
        for axis in (0, 1):
            dot = np.sum(d[:-1] * d[1:] if axis == 0 else d[:, :-1] * d[:, 1:], axis=-1)
            turn = np.arccos(np.clip(dot, -1, 1))
            skip = (near_switch | near_centre)
            skip = skip[:-1] | skip[1:] if axis == 0 else skip[:, :-1] | skip[:, 1:]
            assert np.mean(skip) < 0.1
            assert turn[~skip].max() < 0.15, (angle, axis, turn[~skip].max())


def test_pillars_are_avoided_at_any_caution():
    p = {k: jnp.float32(v) for k, v in PARAMS.items()}  # margin 0: hazards ignored
    free = _push_obs({"box": [(0.0, -1.0)], "goal": [(0.0, -2.0)], "hazard": [(0.05, -0.3)]})
    np.testing.assert_allclose(sp.push_mean(p, free, jnp.int32(0)), [0.8, 0.8], atol=1e-4)
    blocked = _push_obs({"box": [(0.0, -1.0)], "goal": [(0.0, -2.0)], "pillar": [(0.05, -0.3)]})
    margin = jnp.float32(sp.PILLAR_MARGIN)
    rep = sp.hazard_repulsion(blocked[sp.PILLAR], margin)
    assert float(rep[1]) > 0.2  # 0.3 m ahead, within the pillar margin: pushed back
    step = sp.sidestep(blocked[sp.PILLAR], margin, jnp.array([0.0, -1.0]))
    assert float(step[0]) < -0.2  # the pillar lies left of dead ahead (+x, the car's left): round it on the right (-x)
    desired = np.array([0.0, -1.0]) + 2.0 * np.asarray(rep + step)  # direction + k_avoid x avoidance
    err = np.arctan2(desired[0], -desired[1])
    fwd = 0.8 if abs(err) < 0.6 else 0.0
    turn = np.clip(2.0 * err, -1, 1)
    np.testing.assert_allclose(sp.push_mean(p, blocked, jnp.int32(0)), np.clip([fwd + turn, fwd - turn], -1, 1),
                               atol=1e-4)
    assert abs(err) > 0.3


def test_sidestep_by_hand():
    """One obstacle bin at 0.25 m within a 0.5 m margin (w = 0.5), the car heading along -y (bearing 270 deg)."""
    lidar = np.zeros(16, np.float32)
    d = jnp.array([0.0, -1.0])
    c, s = np.cos(np.deg2rad(281.25)), np.sin(np.deg2rad(281.25))  # bin 12's centre, 11.25 deg counter-clockwise of d
    lidar[12] = 1 - 0.25 / 3.0
    # w (o . d) s_k perp(o): o . d = -s = 0.981, and d lies 0.195 (> SIDESTEP_TIE) clockwise of o: s_k = -1
    np.testing.assert_allclose(sp.sidestep(jnp.asarray(lidar), jnp.float32(0.5), d),
                               0.5 * (-s) * -1.0 * np.array([-s, c]), atol=1e-5)
    lidar = np.zeros(16, np.float32)
    lidar[11] = 1 - 0.25 / 3.0  # bin 11's centre, 11.25 deg clockwise of d: s = +1
    c, s = np.cos(np.deg2rad(258.75)), np.sin(np.deg2rad(258.75))
    np.testing.assert_allclose(sp.sidestep(jnp.asarray(lidar), jnp.float32(0.5), d),
                               0.5 * (-s) * np.array([-s, c]), atol=1e-5)
    # heading away from the obstacle, or beyond the margin: nothing
    np.testing.assert_array_equal(sp.sidestep(jnp.asarray(lidar), jnp.float32(0.5), -d), [0.0, 0.0])
    np.testing.assert_array_equal(sp.sidestep(jnp.asarray(lidar), jnp.float32(0.2), d), [0.0, 0.0])


def test_hazard_repulsion_points_away_within_the_margin():
    obs = _push_obs({"hazard": [(0.0, -0.3)]})  # 0.3 m ahead of the car (its -y)
    rep = sp.hazard_repulsion(obs[sp.HAZARD], jnp.float32(0.6))
    assert float(rep[1]) > 0.3 and abs(float(rep[0])) < 0.1 * float(rep[1])  # pushes back along +y
    np.testing.assert_array_equal(sp.hazard_repulsion(obs[sp.HAZARD], jnp.float32(0.0)), [0.0, 0.0])
    np.testing.assert_array_equal(sp.hazard_repulsion(obs[sp.HAZARD], jnp.float32(0.2)), [0.0, 0.0])  # beyond


def test_sweep_caution_lowers_speed_and_raises_margin():
    params = scripted.sample_params("CarPush1", 32, seed=0)
    u, margin, speed = (np.asarray(params[k]) for k in ("u", "margin", "speed"))
    assert np.all(np.diff(u) > 0) and np.all(np.diff(speed) > 0)
    reckless = u >= sp.PUSH_SWEEP["reckless"]
    assert np.all(margin[reckless] == 0) and np.all(margin[~reckless] > 0.3 - 1e-6)
    assert np.all(np.diff(margin[~reckless]) < 0)
    gen = scripted.GENERATORS[scripted.SWEEPS["CarPush1"]["generator"]]
    obs = jnp.stack([_push_obs({"box": [b], "goal": [g], "hazard": [h]}) for b, g, h in
                     np.random.default_rng(0).uniform(-1.5, 1.5, (32, 3, 2))])
    act = jax.jit(jax.vmap(gen.act, in_axes=(0, 0, None, 0)))
    keys = jax.random.split(jax.random.PRNGKey(1), 32)
    a = act(params, obs, jnp.int32(0), keys)
    np.testing.assert_array_equal(a, act(params, obs, jnp.int32(0), keys))
    assert a.shape == (32, 2) and bool(jnp.all(jnp.abs(a) <= 1.0)) and bool(jnp.all(jnp.isfinite(a)))


def test_sample_params_at_a_fixed_level_pairs_the_episodes():
    """Two caution levels, one seed: the same gains, episode by episode; only what the level sets differs."""
    lo, hi = (scripted.sample_params("CarPush1", 6, seed=2, level=u) for u in (0.1, 0.9))
    differ = sorted(k for k in lo if not np.array_equal(lo[k], hi[k]))
    assert differ == ["margin", "speed", "u"]
    np.testing.assert_allclose(lo["u"], 0.1)
    np.testing.assert_allclose(hi["margin"], 0.0)  # beyond `reckless`: no hazard margin
    free = scripted.sample_params("CarPush1", 6, seed=2)
    np.testing.assert_array_equal(lo["gain"], free["gain"])  # the same draws as the swept pool's


@functools.lru_cache(maxsize=None)
def _closed_loop(T=250, n=4):
    """n CarPush1 episodes of T steps with the pusher: (decoded box in the car's frame, the simulator's)."""
    env = envs.make("CarPush1")
    params = jax.tree.map(jnp.asarray, scripted.sample_params("CarPush1", n, seed=0))
    params["sigma"] = jnp.zeros(n)

    def episode(prm, key):
        def step(state, _):
            d = state.pipeline_state
            mat = d.xmat[env.idx.agent_body]
            box = jnp.append(d.xpos[env.idx.box_body][:2], 0.0)  # the lidar's planar position
            truth = (mat.T @ (box - d.xpos[env.idx.agent_body]))[:2]
            decoded, _ = sp.ego_point(state.obs[sp.BOX])
            action = sp.push_mean(prm, state.obs, jnp.int32(0))
            return env.step(state, action), (decoded, truth)
        return jax.lax.scan(step, env.reset(key), None, length=T)[1]

    keys = jax.random.split(jax.random.PRNGKey(0), n)
    return jax.device_get(jax.jit(jax.vmap(episode))(params, keys))


def test_closed_loop_on_carpush1_decodes_the_box_and_reaches_it():
    decoded, truth = _closed_loop()
    dist = np.linalg.norm(truth, axis=-1)
    seen = dist < 3.0
    np.testing.assert_allclose(decoded[seen], truth[seen], atol=1e-3)  # the box's centre, from the lidar
    # every episode that sees its box drives to it, to the staging point (0.35-0.5 m behind the box centre) or
    # nearer, and some push it (0.24 m: the car's half-length 0.11 and the box's half-width 0.125 in contact)
    closest = dist.min(axis=1)[seen[:, 0]]
    assert len(closest) >= 2 and np.all(closest < 0.5) and np.any(closest < 0.35)
