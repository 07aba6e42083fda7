"""The scripted Car pusher (train.scripted_push): lidar decoding against the pseudo-lidar and the simulator,
hand-computed targets and wheel commands, the sweep, and a closed loop on CarPush1."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.navigation import lidar as lidar_lib
from train import scripted
from train import scripted_push as sp

PARAMS = dict(behind=0.2, latw=0.12, ahead=0.3, latk=1.0, stand=0.4, speed=0.8, gain=2.0, k_avoid=2.0,
              margin=0.0)


def _rot(yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32)


def _push_obs(objects, agent=(0.0, 0.0), yaw=0.0):
    """A CarPush observation: zero sensors, then lidars of goal, hazards, pillars, box (`objects`: group ->
    [K, 2] world positions) for an agent at `agent` / `yaw`."""
    groups = [np.asarray(objects.get(g, np.zeros((0, 2))), np.float32).reshape(-1, 2)
              for g in ("goal", "hazard", "pillar", "box")]
    pos = np.concatenate(groups)
    group = np.concatenate([np.full(len(p), i) for i, p in enumerate(groups)]).astype(int)
    lid = lidar_lib.pseudo_lidar(jnp.asarray(pos), group, 4, jnp.array([agent[0], agent[1], 0.1]),
                                 jnp.asarray(_rot(yaw)), 16, 3.0)
    return jnp.concatenate([jnp.zeros(sp.CAR_SENSORS), lid]).astype(jnp.float32)


@pytest.mark.parametrize("point,agent,yaw", [((1.2, -0.4), (0.0, 0.0), 0.3), ((-0.7, 0.9), (0.2, -0.1), 2.9),
                                             ((0.3, -1.5), (-0.5, 0.4), -1.7), ((2.0, 0.0), (0.0, 0.0), 0.0)])
def test_ego_point_inverts_the_pseudo_lidar(point, agent, yaw):
    obs = _push_obs({"box": [point]}, agent, yaw)
    ego, seen = sp.ego_point(obs[sp.BOX])
    want = _rot(yaw)[:2, :2].T @ (np.asarray(point) - np.asarray(agent))
    assert bool(seen)
    np.testing.assert_allclose(ego, want, atol=1e-4)
    far = _push_obs({"box": [(3.5, 0.0)]})
    assert not bool(sp.ego_point(far[sp.BOX])[1])  # beyond the 3 m range: nothing seen


def test_push_target_and_wheels_by_hand():
    p = {k: jnp.float32(v) for k, v in PARAMS.items()}
    # The car (forward = body -y) 1 m behind the box on the box-goal line: push straight on at full speed.
    target, pushing = sp.push_target(p, jnp.array([0.0, -1.0]), jnp.array([0.0, -2.0]))
    assert bool(pushing)
    np.testing.assert_allclose(target, [0.0, -1.3], atol=1e-6)  # box + ahead * u
    obs = _push_obs({"box": [(0.0, -1.0)], "goal": [(0.0, -2.0)]})
    np.testing.assert_allclose(sp.push_mean(p, obs, jnp.int32(0)), [0.8, 0.8], atol=1e-4)
    # Beside the push line (lateral offset 1 m): go to the staging point box - stand * u.
    target, pushing = sp.push_target(p, jnp.array([1.0, 0.0]), jnp.array([1.0, -1.0]))
    assert not bool(pushing)
    np.testing.assert_allclose(target, [1.0, 0.4], atol=1e-6)
    # That point is 112 deg off the car's heading, towards its body +x: no drive, a full turn in place,
    # wheels (f + turn, f - turn) = (1, -1) (the sign that turns the Car towards a positive error, found on the env).
    obs = _push_obs({"box": [(1.0, 0.0)], "goal": [(1.0, -1.0)]})
    np.testing.assert_allclose(sp.push_mean(p, obs, jnp.int32(0)), [1.0, -1.0], atol=1e-4)
    # In the way (the car between the box and the goal): a waypoint 0.5 m beside the box.
    target, pushing = sp.push_target(p, jnp.array([0.0, 1.0]), jnp.array([0.0, -1.0]))
    assert not bool(pushing)
    np.testing.assert_allclose(target, [0.5, 1.2], atol=1e-6)  # box + side * 0.5 n - 0.2 u, lat = 0: side +1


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
