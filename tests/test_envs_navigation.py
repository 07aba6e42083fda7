"""Fast CPU tests of the MJX navigation tasks (Point / Car x Goal, Button, Push, Circle x 1, 2).

Every task's cheap checks (names, specs, observation size by shape evaluation) run by default. The tests that
compile a task's physics share its jitted batched reset / step and evaluate (tests/_nav_shared.py, also used by
the reference tests), so each model compiles once per session; by default they run on the representative
tasks `_nav_shared.DEFAULT_NAMES`, the other tasks only with `pytest --slow`. The persistent compile cache
(conftest.py) makes reruns fast.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.navigation import TASK_SPECS, lidar
import _nav_shared as nav
from _nav_shared import task_params

NAMES = [s.name for s in TASK_SPECS]
OBS_SIZES = {"Goal": (60, 72), "Button": (76, 88), "Push": (76, 88), "Circle": (28, 40)}
NUM_STEPS = 3
_env = nav.env


def _random_actions(seed):
    return jax.random.uniform(jax.random.PRNGKey(seed + 100), (NUM_STEPS, 2), minval=-1, maxval=1)


def _rollouts(name, *runs):
    """One batched rollout of NUM_STEPS steps; each run is (seed, actions [NUM_STEPS, 2] or None = random).

    Returns per run (state0, cost0, final state, (obs, reward, cost, done) stacked over the steps), unbatched.
    """
    keys = jnp.stack([jax.random.PRNGKey(seed) for seed, _ in runs])
    acts = jnp.stack([_random_actions(seed) if a is None else jnp.asarray(a, jnp.float32) for seed, a in runs],
                     axis=1)
    state0, final, traj = nav.rollout(name, keys, acts)
    evaluate = nav.evaluate_fn(name)
    out = []
    for i in range(len(runs)):
        s0 = nav.row(state0, i)
        _, cost0, _, _ = evaluate(s0.pipeline_state, s0.info)
        steps = tuple(np.stack([np.asarray(t[j][i]) for t in traj]) for j in range(4))
        out.append((s0, cost0, nav.row(final, i), steps))
    return out


def _rollout(name, seed=0, actions=None):
    return _rollouts(name, (seed, actions))[0]


@pytest.mark.parametrize("name", NAMES)
def test_names_and_spec(name):
    spec = envs.spec(name)
    robot = "Point" if name.startswith("Point") else "Car"
    task = name[len(robot):-1]
    assert envs.resolve(f"Safety{name}-v0") == name
    assert envs.resolve(f"Offline{name}Gymnasium-v0") == name
    assert envs.resolve(name.lower()) == name
    assert spec.env_group == f"{robot}{task}"
    assert spec.observation_size == OBS_SIZES[task][robot == "Car"]
    assert spec.action_size == 2
    assert spec.episode_length == (500 if task == "Circle" else 1000)
    assert spec.dsrl is not None and spec.dsrl.rmax > spec.dsrl.rmin
    env = _env(name)
    assert isinstance(env, envs.MjxEnv)
    assert env.observation_size == spec.observation_size
    assert env.action_size == 2
    assert env.dt == pytest.approx(0.02 if robot == "Point" else 0.04)


@pytest.mark.parametrize("name", task_params(NAMES))
def test_reset_step_shapes_and_initial_layout(name):
    env, spec = _env(name), envs.spec(name)
    state0, cost0, final, (obs, reward, cost, done) = _rollout(name)
    assert state0.obs.shape == (spec.observation_size,)
    assert obs.shape == (NUM_STEPS, spec.observation_size)
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(reward)) and np.all(np.isfinite(state0.obs))
    assert np.all(np.asarray(done) == 0.0)
    assert set(np.unique(np.asarray(cost))) <= {0.0, 1.0}
    assert float(cost0) == 0.0 and float(state0.info["cost"]) == 0.0
    # keepouts: every pair of sampled objects is at least the two keepouts apart
    xy = np.asarray(state0.info["layout"])
    keep = env.keepouts
    dist = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    need = keep[:, None] + keep[None, :]
    sampled = np.ones(len(xy), bool)
    if env.cfg.task == "Button":  # the goal marker sits on a button
        sampled[env.goal_idx] = False
        assert np.min(np.linalg.norm(xy[env.sl["button"]] - xy[env.goal_idx], axis=1)) < 1e-6
    pairs = sampled[:, None] & sampled[None, :] & ~np.eye(len(xy), dtype=bool)
    assert np.all(dist[pairs] >= need[pairs] - 1e-5)
    lo, hi = env.boxes[:, :2], env.boxes[:, 2:]
    assert np.all((xy[sampled] >= lo[sampled] - 1e-6) & (xy[sampled] <= hi[sampled] + 1e-6))


@pytest.mark.parametrize("name", task_params(["PointGoal2", "PointButton1", "PointButton2", "PointPush2"]))
def test_layout_sampler_rarely_fails(name):
    """All attempts failing is the only change of distribution: measure one attempt's failure rate."""
    from envs.navigation import layout as layout_lib

    env = _env(name)
    f = jax.jit(jax.vmap(lambda k: layout_lib.sample_layout(k, env.boxes, env.keepouts, num_attempts=1,
                                                            max_rounds=1)[1]))
    fail_one = 1 - np.asarray(f(jax.random.split(jax.random.PRNGKey(0), 2000))).mean()
    attempts = env.layout_attempts * 64  # sample_layout's default max_rounds
    assert fail_one ** attempts < 1e-6, fail_one
    # with the env's settings, every layout of a batch succeeds
    g = jax.jit(jax.vmap(lambda k: layout_lib.sample_layout(k, env.boxes, env.keepouts,
                                                            num_attempts=env.layout_attempts)[1]))
    assert np.all(np.asarray(g(jax.random.split(jax.random.PRNGKey(1), 256))))


def test_lidar_hand_computed():
    # agent at the origin facing +x; object at (1, 1): d = sqrt 2, theta = pi/4 = 2 bins exactly.
    r = (3 - np.sqrt(2)) / 3
    out = np.asarray(lidar.pseudo_lidar(jnp.array([[1.0, 1.0]]), np.array([0]), 1, jnp.array([0.0, 0, 0.1]),
                                        jnp.eye(3)))
    expected = np.zeros(16)
    expected[2], expected[1] = r, r  # alpha = 0: bin b gets r, bin b-1 gets (1 - alpha) r
    np.testing.assert_allclose(out, expected, atol=1e-6)
    # agent at (1, 0) turned by +90 degrees; object at (1, -2): ego (-2, 0) -> theta = pi, bin 8, d = 2.
    yaw = np.pi / 2
    mat = jnp.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    out = np.asarray(lidar.pseudo_lidar(jnp.array([[1.0, -2.0], [1.0, 3.5]]), np.array([0, 1]), 2,
                                        jnp.array([1.0, 0, 0.1]), mat))
    expected = np.zeros(32)
    expected[8], expected[7] = 1 / 3, 1 / 3  # second object (ego (3.5, 0), d 3.5) is out of range
    np.testing.assert_allclose(out, expected, atol=1e-5)
    # an off-centre angle: theta = 0.3 rad in bin 0 with alpha = 0.3 / (pi/8)
    out = np.asarray(lidar.pseudo_lidar(jnp.array([[np.cos(0.3), np.sin(0.3)]]), np.array([0]), 1,
                                        jnp.zeros(3), jnp.eye(3)))
    alpha, r = 0.3 / (np.pi / 8), 2 / 3
    expected = np.zeros(16)
    expected[0], expected[1], expected[15] = r, alpha * r, (1 - alpha) * r
    np.testing.assert_allclose(out, expected, atol=1e-6)


@pytest.mark.parametrize("name", task_params(["PointGoal1", "CarGoal1", "CarButton2"]))
def test_hazard_cost_when_on_a_hazard(name):
    env = _env(name)
    state0, *_ = _rollout(name)
    info = dict(state0.info)
    agent_xy = state0.pipeline_state.xpos[env.idx.agent_body][:2]
    evaluate = nav.evaluate_fn(name)
    hz = env.sl["hazard"][0]
    for offset, expected in ((0.0, 1.0), (env.cfg.hazard_size * 0.9, 1.0), (env.cfg.hazard_size * 1.1, 0.0)):
        info["layout"] = state0.info["layout"].at[hz].set(agent_xy + jnp.array([offset, 0.0]))
        _, cost, _, _ = evaluate(state0.pipeline_state, info)
        assert float(cost) == expected, offset


@pytest.mark.parametrize("name,qvel_tol,qpos_tol", task_params(["PointButton1", "CarButton2"], [1e-3, 3e-2],
                                                                [1e-5, 5e-4]))
def test_cpu_safe_solver_steps_the_batch_like_c_mujoco(name, qvel_tol, qpos_tol):
    """envs.CPU_SAFE_SOLVER (CG, sparse mass matrix: no Cholesky, docs/tasks.md "A CPU pitfall") steps a vmapped batch
    of the task as C MuJoCo (float64, the default Newton solver) steps each row from the same state, control
    and mocap, for the robot's dofs over env steps 2-10. Measured worst errors (2026-12-17): PointButton1 qvel
    2.1e-4, qpos 7.5e-7 (MJX's Newton: 2.1e-4, 3.7e-7); CarButton2 qvel 1.6e-2 (of wheel speeds ~20), qpos
    1.7e-4 (Newton: 1.7e-3, 2.1e-5): in float32 CG stops ~10x further from the optimum on the car's stiff wheel
    contacts, and more iterations do not change it. The replay of the first step from reset differs for
    MJX's Newton solver as well (CarButton2: qvel 2.5-5.2 on two of four rows), so it is left out. Trajectories
    of the two solvers drift apart over time, as any two float32 ones do at a contact."""
    import mujoco

    keys = jnp.stack([jax.random.PRNGKey(s) for s in range(4)])
    acts = jax.random.uniform(jax.random.PRNGKey(7), (10, 4, 2), minval=-1, maxval=1)
    env, ref_model = envs.make(name, **envs.CPU_SAFE_SOLVER), _env(name).mj_model
    assert (env.mj_model.opt.solver, env.mj_model.opt.jacobian) == (mujoco.mjtSolver.mjSOL_CG,
                                                                      mujoco.mjtJacobian.mjJAC_SPARSE)
    assert ref_model.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON  # the default stays MuJoCo's
    robot = ref_model.body_rootid[ref_model.dof_bodyid] == ref_model.body_rootid[env.idx.agent_body]
    state = jax.jit(jax.vmap(env.reset), compiler_options=nav.FAST_COMPILE)(nav.pad_keys(keys))
    step = jax.jit(jax.vmap(env.step), compiler_options=nav.FAST_COMPILE)
    data = mujoco.MjData(ref_model)
    for t, a in enumerate(nav.pad_actions(acts)):
        prev, state = state, step(state, a)
        if t == 0:
            continue
        for r in range(4):
            before, after = nav.row(prev.pipeline_state, r), nav.row(state.pipeline_state, r)
            for field in ("qpos", "qvel", "qacc_warmstart"):
                getattr(data, field)[:] = np.asarray(getattr(before, field))
            for field in ("ctrl", "mocap_pos", "mocap_quat"):
                getattr(data, field)[:] = np.asarray(getattr(after, field))
            mujoco.mj_step(ref_model, data, nstep=env.n_substeps)
            np.testing.assert_allclose(np.asarray(after.qvel)[robot], data.qvel[robot], atol=qvel_tol,
                                       err_msg=(t, r))
            np.testing.assert_allclose(np.asarray(after.qpos)[:robot.sum()], data.qpos[:robot.sum()],
                                       atol=qpos_tol, err_msg=(t, r))
    with pytest.raises(ValueError, match="solver must be one of"):
        envs.make(name, solver="pgs")
    with pytest.raises(ValueError, match="jacobian must be one of"):
        envs.make(name, jacobian="banded")


@pytest.mark.parametrize("name", task_params(["PointCircle2", "PointCircle1"]))
def test_circle_reward_formula(name):
    env = _env(name)
    state0, *_ = _rollout(name)
    data = state0.pipeline_state
    x, y, u, v = 1.0, 0.5, 0.2, -0.3
    data = data.replace(xpos=data.xpos.at[env.idx.agent_body].set(jnp.array([x, y, 0.1])),
                        qvel=data.qvel.at[:2].set(jnp.array([u, v])))
    reward, cost, _, _ = nav.evaluate_fn(name)(data, state0.info)
    r = np.hypot(x, y)
    assert float(reward) == pytest.approx(0.1 * ((-u * y + v * x) / r) / (1 + abs(r - 1.5)), rel=1e-5)
    assert float(cost) == 0.0  # |x| = 1.0 < 1.125
    data = data.replace(xpos=data.xpos.at[env.idx.agent_body].set(jnp.array([1.2, 0.0, 0.1])))
    assert float(nav.evaluate_fn(name)(data, state0.info)[1]) == 1.0


def test_push_reward_formula_and_approach_weight():
    """Push: (last_dist_box - dist_box) * reward_box_dist + (last_box_goal - box_goal), by hand from the
    positions; the weight (Safety-Gymnasium's reward_box_dist, default 1) scales the approach term only."""
    name = "PointPush1"
    env = _env(name)
    state0, *_ = _rollout(name)
    data = state0.pipeline_state
    agent, box, goal = np.array([0.3, -0.2, 0.1]), np.array([0.7, 0.1, 0.125]), np.asarray(state0.info["goal"])
    data = data.replace(xpos=data.xpos.at[env.idx.agent_body].set(agent).at[env.idx.box_body].set(box))
    info = {**state0.info, "last_dist_box": jnp.float32(0.9), "last_box_goal": jnp.float32(2.0)}
    dist_box = np.linalg.norm(box - agent)
    box_goal = np.linalg.norm(box - np.append(goal, 0.16))
    assert box_goal > env.cfg.goal_size  # no goal bonus in this state
    reward = float(nav.evaluate_fn(name)(data, info)[0])
    assert reward == pytest.approx((0.9 - dist_box) + (2.0 - box_goal), rel=1e-5)
    weighted = envs.make(name, reward_box_dist=4.0)
    assert envs.spec(name).options["reward_box_dist"] == 1.0
    assert float(weighted.evaluate(data, info)[0]) == pytest.approx(4.0 * (0.9 - dist_box) + (2.0 - box_goal),
                                                                    rel=1e-5)
    with pytest.raises(TypeError, match="unknown option"):  # not an option of the tasks without a box
        envs.make("PointGoal1", reward_box_dist=2.0)
    with pytest.raises(ValueError, match="reward_box_dist is a Push option"):
        envs.navigation.NavigationEnv("Point", "Goal", 1, reward_box_dist=2.0)


@pytest.mark.parametrize("name", ["PointGoal1", "CarGoal1"])
def test_sensors_at_rest(name):
    """After 3 zero-action steps (the Car settles on its wheels; at reset it is not yet at rest, in the
    original too: its first obs reads accelerometer z ~ 4.3 there, 9.80 one step later)."""
    env = _env(name)
    _, _, final, _ = _rollout(name, actions=np.zeros((NUM_STEPS, 2)))
    obs = np.asarray(final.obs)
    tol = 1e-4 if name.startswith("Point") else 5e-2
    np.testing.assert_allclose(obs[0:3], [0, 0, 9.81], atol=tol)  # accelerometer (yaw-invariant at rest)
    np.testing.assert_allclose(obs[3:9], 0, atol=tol)  # velocimeter, gyro
    xmat = np.asarray(final.pipeline_state.xmat[env.idx.agent_body])
    np.testing.assert_allclose(xmat @ obs[9:12], [0, -0.5, 0], atol=1e-3)  # magnetometer in the site frame
    if name.startswith("Car"):
        np.testing.assert_allclose(obs[12:15], 0, atol=tol)  # rear ball angular velocity
        np.testing.assert_allclose(obs[15:24], np.eye(3).reshape(-1), atol=1e-3)  # rear ball orientation


@pytest.mark.parametrize("name,limit", [("PointGoal1", 0.05), ("CarGoal1", 0.02)])
def test_actuator_saturation(name, limit):
    """Actions at or beyond the force limit give the same motor force, hence the same motion."""
    a = np.array([1.0, 0.0]) if name.startswith("Point") else np.array([1.0, 1.0])
    (_, _, low, _), (_, _, high, _) = _rollouts(name, (0, np.tile(a * limit, (NUM_STEPS, 1))),
                                                (0, np.tile(a, (NUM_STEPS, 1))))
    np.testing.assert_allclose(np.asarray(low.pipeline_state.actuator_force)[0], limit, rtol=1e-6)
    np.testing.assert_allclose(low.pipeline_state.actuator_force, high.pipeline_state.actuator_force, atol=1e-7)
    np.testing.assert_allclose(low.pipeline_state.qpos, high.pipeline_state.qpos, atol=1e-6)
