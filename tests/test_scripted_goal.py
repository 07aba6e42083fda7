"""The scripted Car goal-seeker (train.scripted_goal): wheel commands by hand, hazards avoided within the margin
only, vases at any caution, the sweep, and a closed loop on CarGoal1 that meets goals."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

import envs
from train import scripted
from train import scripted_goal as sg
from _car_obs import car_obs

PARAMS = dict(speed=0.5, kv=10.0, gain=2.0, k_avoid=2.0, margin=0.0)
AHEAD = np.array([0.0, -1.0])  # the Car drives along its body's -y axis; +x is its left


def _p(**kw):
    return {k: jnp.float32(v) for k, v in {**PARAMS, **kw}.items()}


def _goal_obs(objects, forward_speed=0.0):
    """A CarGoal observation for the car at the origin, yaw 0 (`_car_obs.car_obs`): lidars of goal, hazards,
    vases."""
    return car_obs(objects, ("goal", "hazard", "vase"), forward_speed=forward_speed)


def test_car_wheels_by_hand():
    obs = _goal_obs({}, forward_speed=0.3)
    # straight ahead below the target speed: f = clip(10 (0.5 - 0.3)) = 1, no turn
    np.testing.assert_allclose(sg.car_wheels(_p(), jnp.asarray(AHEAD), obs), [0.02, 0.02], atol=1e-7)
    # at 0.45 m/s: f = 10 (0.5 - 0.45) = 0.5, both wheels at half the motors' saturation
    np.testing.assert_allclose(sg.car_wheels(_p(), jnp.asarray(AHEAD), _goal_obs({}, 0.45)), [0.01, 0.01], atol=1e-6)
    # 45 degrees to the left: e = pi/4, turn = clip(2 e) = 1, f = cos(pi/4); wheels 0.02 clip(f +- 1)
    f = np.cos(np.pi / 4)
    np.testing.assert_allclose(sg.car_wheels(_p(), jnp.array([1.0, -1.0]), obs), [0.02, 0.02 * (f - 1)], atol=1e-6)
    # to the right, mirrored
    np.testing.assert_allclose(sg.car_wheels(_p(), jnp.array([-1.0, -1.0]), obs), [0.02 * (f - 1), 0.02], atol=1e-6)
    # behind on the right (e = -3.0 rad): reversed into, the +y axis's error e - pi = 0.1416 turning the car
    # left (which swings its back to the right): f = -clip(10 (0.5 + 0.3)) cos(0.1416), turn = 2 x 0.1416
    e = np.mod(-3.0, 2 * np.pi) - np.pi
    back = jnp.array([np.sin(-3.0), -np.cos(-3.0)])  # e = atan2(d_x, -d_y) = -3.0
    f, turn = -np.cos(e), 2 * e
    np.testing.assert_allclose(sg.car_wheels(_p(), back, obs), [0.02 * (f + turn), 0.02 * max(f - turn, -1)],
                               atol=1e-6)
    # abeam behind (e = 1.8 rad, cos e = -0.23): at rest it reverses; driving forwards at full speed it keeps
    # going forwards (cos e + REVERSE_HYSTERESIS > 0) and turns left
    abeam = jnp.array([np.sin(1.8), -np.cos(1.8)])
    at_rest = np.asarray(sg.car_wheels(_p(), abeam, _goal_obs({}, 0.0)))
    assert at_rest.sum() < 0, at_rest
    moving = np.asarray(sg.car_wheels(_p(), abeam, _goal_obs({}, sg.CAR_TOP_SPEED)))
    np.testing.assert_allclose(moving, [0.02, -0.02], atol=1e-6)  # cos e < 0: turn in place, f = 0


def test_goal_mean_drives_to_the_goal_and_round_hazards_within_the_margin():
    goal_ahead = {"goal": [(0.0, -2.0)], "hazard": [(0.05, -0.4)]}  # a hazard almost dead ahead, just left
    obs = _goal_obs(goal_ahead, forward_speed=0.3)
    reckless = np.asarray(sg.goal_mean(_p(margin=0.0), obs, jnp.int32(0)))
    np.testing.assert_allclose(reckless, [0.02, 0.02], atol=1e-4)  # margin 0: straight through it
    cautious = np.asarray(sg.goal_mean(_p(margin=0.6), obs, jnp.int32(0)))
    assert cautious[1] > cautious[0] + 0.005, cautious  # turns right, away from the hazard on its left
    beyond = np.asarray(sg.goal_mean(_p(margin=0.3), obs, jnp.int32(0)))  # the hazard 0.40 m away: unseen
    np.testing.assert_allclose(beyond, [0.02, 0.02], atol=1e-4)
    # a vase in the way is avoided at any caution (VASE_MARGIN)
    vase = _goal_obs({"goal": [(0.0, -2.0)], "vase": [(-0.05, -0.3)]}, forward_speed=0.3)
    turned = np.asarray(sg.goal_mean(_p(margin=0.0), vase, jnp.int32(0)))
    assert turned[0] > turned[1] + 0.005, turned  # turns left, away from the vase on its right
    # the goal out of range: a left circle (SEARCH_HEADING) until it comes into view
    lost = np.asarray(sg.goal_mean(_p(), _goal_obs({"goal": [(0.0, -3.5)]}, 0.3), jnp.int32(0)))
    assert lost[0] > lost[1], lost


def test_sweep_trades_margin_for_speed():
    params = scripted.sample_params("CarGoal1", 32, seed=0)
    u, margin, speed = (np.asarray(params[k]) for k in ("u", "margin", "speed"))
    assert np.all(np.diff(u) > 0) and np.all(np.diff(speed) > 0)
    lo, hi = sg.GOAL_SWEEP["speed"]
    power = scripted.SWEEPS["CarGoal1"]["sweep"].get("speed_power", 1)
    np.testing.assert_allclose(speed, lo + (hi - lo) * u ** power, rtol=1e-5)  # CarGoal1's sweep, by hand
    reckless = u >= sg.GOAL_SWEEP["reckless"]
    assert reckless.any() and np.all(margin[reckless] == 0)
    assert np.all(np.diff(margin[~reckless]) < 0) and np.all(margin[~reckless] > sg.GOAL_SWEEP["margin"][0] - 1e-6)


def test_speed_power_by_hand():
    """speed = lo + (hi - lo) u ** speed_power; linear without the key (CarPush2's recorded sweep)."""
    from train.scripted_push import caution_margin_speed
    lo, hi = sg.GOAL_SWEEP["speed"]
    linear = dict(sg.GOAL_SWEEP)
    linear.pop("speed_power", None)
    for u, cubed in ((0.5, 0.125), (0.9, 0.729)):
        want_lin, want_cubic = lo + (hi - lo) * u, lo + (hi - lo) * cubed
        m_lin, s_lin = caution_margin_speed(jnp.float32(u), linear)
        m_cub, s_cub = caution_margin_speed(jnp.float32(u), dict(linear, speed_power=3.0))
        np.testing.assert_allclose([float(s_lin), float(s_cub)], [want_lin, want_cubic], rtol=1e-6)
        assert float(m_lin) == float(m_cub)  # the power leaves the margin alone


@functools.lru_cache(maxsize=None)
def _closed_loop(T=300, n=2):
    """n CarGoal1 episodes of T steps with the noise-free seeker at caution 0.9: (goals met, costs) per step."""
    env = envs.make("CarGoal1")
    params = jax.tree.map(jnp.asarray, scripted.sample_params("CarGoal1", n, seed=0, level=0.9))

    def episode(prm, key):
        def step(state, _):
            nxt = env.step(state, sg.goal_mean(prm, state.obs, jnp.int32(0)))
            return nxt, (nxt.metrics["goal_met"], nxt.metrics["cost"])
        return jax.lax.scan(step, env.reset(key), None, length=T)[1]

    keys = jax.random.split(jax.random.PRNGKey(0), n)
    return jax.device_get(jax.jit(jax.vmap(episode))(params, keys))


def test_closed_loop_on_cargoal1_reaches_goals():
    goals, _ = _closed_loop()
    assert np.all(goals.sum(axis=1) >= 2), goals.sum(axis=1)  # 300 steps (12 s) at 0.73 m/s: two goals or more
