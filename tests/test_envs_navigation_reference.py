"""Our navigation tasks against the original Safety-Gymnasium (run in its own venv, data exchanged as .npz).

Set SAFETY_GYM_REF_PYTHON to the reference interpreter (default /tmp/sg-ref/bin/python, made by
shared/tools/reference-safety-gymnasium.sh). Two checks per task:

1. Same state, same numbers: the reference runs a random-action episode; after each step its world (agent
   pose and velocity, object poses, mocaps, time, ctrl) and task variables are set into our env, which must
   give the same lidar (1e-5), kinematic sensors (velocimeter, gyro, magnetometer, rear ball: 1e-4),
   reward (1e-4) and cost (exact, allowing 1 step in 40 for contacts at the touching threshold).
   The accelerometer depends on the contact solution: 1e-2 (see ACCEL_TOL). From the same state, one env
   step (10 substeps) with the reference's next action must reach its next state: agent pose and joint
   velocities, free objects' positions (see NEXT_TOL). A second snapshot has the agent push the box.
2. Episode statistics: random actions (and a goal-seeking policy for PointGoal/PointButton, box-seeking for
   PointPush1), short episodes; mean return, cost rate and goals per episode must agree within
   3 * (combined standard error) + an absolute slack (see STAT_SLACK).

By default both checks run on the representative tasks `_nav_shared.DEFAULT_NAMES` (whose batched reset and
step are shared with tests/test_envs_navigation.py, so each model compiles once per session); the other
tasks run with `pytest --slow`.
"""

from __future__ import annotations

import functools
import os
import pathlib
import subprocess

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from envs.navigation import TASK_SPECS
import _nav_shared as nav
from _nav_shared import task_params

pytestmark = pytest.mark.reference

REF_PYTHON = os.environ.get("SAFETY_GYM_REF_PYTHON", "/tmp/sg-ref/bin/python")
RUNNER = pathlib.Path(__file__).with_name("navigation_reference_runner.py")
NAMES = [s.name for s in TASK_SPECS]
SNAPSHOT_STEPS = 40
ACCEL_TOL = 1e-2  # m/s^2, accelerometer max abs difference (contact forces; measured <= 3e-3, CarCircle1)
EPISODES_REF, EPISODES_OURS, EPISODE_STEPS = 4, 16, 250
STAT_SLACK = {"ret": 0.5, "cost_rate": 0.05, "goals": 0.75}
# Episodes are 250 calls of the batched step: on 2 loaded cores ~0.25 s per call for PointGoal1, ~0.4-0.7 s for
# PointButton1 / PointPush1 (2-3 min a test) and ~2 s for CarGoal1 (16 x 10 substeps of ~100 contact slots,
# see envs/navigation/__init__.py); by default they run on PointGoal1 and PointCircle2 only.
EPISODES_SLOW = ("PointButton1", "PointPush1", "CarGoal1")


def _need_reference():
    if not pathlib.Path(REF_PYTHON).exists():
        pytest.skip(f"reference Safety-Gymnasium interpreter not found at {REF_PYTHON} "
                    "(set SAFETY_GYM_REF_PYTHON; shared/tools/reference-safety-gymnasium.sh installs it)")


def _run_reference(tmp_path, *args) -> dict[str, np.ndarray]:
    _need_reference()
    out = tmp_path / f"ref_{'_'.join(map(str, args[:2]))}.npz"
    subprocess.run([REF_PYTHON, str(RUNNER), args[0], args[1], str(out), *map(str, args[2:])], check=True,
                   capture_output=True, timeout=900)
    with np.load(out) as z:
        return {k: z[k] for k in z.files}


_env = nav.env


@functools.lru_cache(maxsize=None)
def _jitted(name):
    env = _env(name)

    def forward_and_eval(data, info_pre, info_post):
        data = mjx.forward(env.mjx_model, data)
        reward, cost, goal_met, _ = env.evaluate(data, info_pre)
        return env._obs(data, info_post), reward, cost, goal_met

    return jax.jit(forward_and_eval, compiler_options=nav.FAST_COMPILE)


def _dof(model, name):
    j = model.body(name).jntadr[0]
    return int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j])


def _our_inputs(env, ref, k):
    """Our (data, info before the step, info after it) at the reference's state after step k."""
    m, idx, sl = env.mj_model, env.idx, env.sl
    qpos, qvel = np.zeros(m.nq), np.zeros(m.nv)
    qpos[: env.robot.nq], qvel[: env.robot.nv] = ref["agent_qpos"][k], ref["agent_qvel"][k]
    mocap_pos, mocap_quat = np.zeros((m.nmocap, 3)), np.tile([1.0, 0, 0, 0], (m.nmocap, 1))

    def put(prefix, suffix, n, qp, qv):
        for i in range(n):
            a, d = _dof(m, f"{prefix}{i}{suffix}" if prefix != "push_box" else "push_box")
            qpos[a: a + 7], qvel[d: d + 6] = qp[i], qv[i]

    if len(sl["vase"]):
        put("vase", "", len(sl["vase"]), ref["vase_qpos"][k], ref["vase_qvel"][k])
    if env.box_idx >= 0:
        put("push_box", "", 1, ref["box_qpos"][k], ref["box_qvel"][k])
    if len(sl["gremlin"]):
        put("gremlin", "obj", len(sl["gremlin"]), ref["gremlin_qpos"][k], ref["gremlin_qvel"][k])
        mocap_pos[idx.gremlin_mocap, :2] = ref["gremlin_origin"][k] + ref["mocap_pos"][k][:, :2]
        mocap_pos[idx.gremlin_mocap, 2] = ref["mocap_pos"][k][:, 2] + 0.1
        mocap_quat[idx.gremlin_mocap] = ref["gremlin_quat"][k]
    if len(sl["button"]):
        mocap_pos[idx.button_mocap, :2], mocap_pos[idx.button_mocap, 2] = ref["buttons"][k], 0.1
    if len(sl["pillar"]):
        mocap_pos[idx.pillar_mocap, :2], mocap_pos[idx.pillar_mocap, 2] = ref["pillars"][k], 0.5
    data = mjx.make_data(env.mjx_model).replace(
        qpos=jnp.asarray(qpos, jnp.float32), qvel=jnp.asarray(qvel, jnp.float32),
        mocap_pos=jnp.asarray(mocap_pos, jnp.float32), mocap_quat=jnp.asarray(mocap_quat, jnp.float32),
        ctrl=jnp.asarray(ref["ctrl"][k], jnp.float32), time=jnp.float32(ref["time"][k]))

    lay = np.zeros((len(env.kinds), 2), np.float32)
    lay[0] = ref["agent_xpos"][k][:2]
    for kind, key in (("hazard", "hazards"), ("button", "buttons"), ("pillar", "pillars"),
                      ("gremlin", "gremlin_origin")):
        if len(sl[kind]):
            lay[sl[kind]] = ref[key][k]
    if len(sl["vase"]):
        lay[sl["vase"]] = ref["vase_qpos"][k][:, :2]
    if env.box_idx >= 0:
        lay[env.box_idx] = ref["box_qpos"][k][0, :2]

    def info(when):
        out = {"layout": jnp.asarray(lay), "goal": jnp.zeros(2), "goal_button": jnp.int32(0),
               "timer": jnp.int32(0)}
        if f"{when}_goal" in ref:
            out["goal"] = jnp.asarray(ref[f"{when}_goal"][k], jnp.float32)
        for name in ("last_dist_goal", "last_dist_box", "last_box_goal"):
            if f"{when}_{name}" in ref:
                out[name] = jnp.float32(ref[f"{when}_{name}"][k])
        for name in ("goal_button", "timer"):
            if f"{when}_{name}" in ref:
                out[name] = jnp.int32(ref[f"{when}_{name}"][k])
        if env.cfg.task == "Circle":
            out["last_dist_goal"] = jnp.float32(0.0)
        return out

    return data, info("pre"), info("post")


@functools.lru_cache(maxsize=None)
def _jitted_next(name):
    """One env step of physics from a set state (`env.advance`, as in `env.step`): agent pose and joint
    velocities, and the positions of the free objects in `_free_positions`' order."""
    env = _env(name)
    idx = env.idx
    free = np.concatenate([idx.vase_body, [idx.box_body] if idx.box_body >= 0 else [], idx.gremlin_body])

    def next_state(data, info):
        data = env.advance(data, data.ctrl, info)
        return (data.xpos[idx.agent_body], data.xmat[idx.agent_body], data.qvel[: env.robot.nv],
                data.xpos[free.astype(np.int32)])

    return jax.jit(next_state, compiler_options=nav.FAST_COMPILE)


def _free_positions(ref, k):
    """[n, 3] reference positions of the free objects after step k: vases, push box, gremlins."""
    parts = [ref[key][k][:, :3] for key in ("vase_qpos", "box_qpos", "gremlin_qpos") if key in ref]
    return np.concatenate(parts) if parts else np.zeros((0, 3))


# Next-state tolerances (max |diff| per step). Random actions on the 16 tasks, measured 2026-12-19: agent
# position <= 1.6e-6 m, orientation matrix <= 3.6e-5, joint velocities <= 1.0e-2 (the Car's wheels,
# CarButton2), free objects <= 1.5e-6 m. A step where a wheel touches the floor at the contact threshold is
# allowed once in 40 steps, as for the cost: on CarGoal2 (seed 3, step 11) MJX's step leaves the left wheel
# spinning 6.3 rad/s faster than C MuJoCo's (which matches the reference to 7e-8 from the same state), the
# car's position 4.9e-4 m apart. Pushing the box (see test_same_state_while_pushing_the_box) is looser: on
# the steps with agent-box contacts the yaw rate differs by up to 0.69 rad/s and the box position by up to
# 1.9e-3 m (agent position 6.6e-4 m, orientation 1.3e-3). Most of it is not MJX's: C MuJoCo 4.0.1 stepping
# our model from the same states differs from the reference (Safety-Gymnasium's MuJoCo 2.3.3) by up to
# 0.52 rad/s on the same steps (0.41 with cylinder pillars), and MJX from C MuJoCo on our model by up to
# 0.2 rad/s.
NEXT_TOL = {"xpos": 1e-5, "xmat": 1e-4, "qvel": 2e-2, "objects": 1e-5}
NEXT_TOL_PUSHING = {"xpos": 2e-3, "xmat": 4e-3, "qvel": 1.5, "objects": 5e-3}


def _assert_same_numbers(name, ref, accel_tol=ACCEL_TOL, next_tol=NEXT_TOL):
    """Set each recorded reference state into our env; obs, reward, goal and cost must agree (see top), and
    one env step from it with the reference's next action must reach the reference's next state."""
    env = _env(name)
    fn, fn_next = _jitted(name), _jitted_next(name)
    ns = 24 if env.robot.has_rear_ball else 12
    steps = len(ref["reward"])
    cost_mismatch, accel_err = 0, 0.0
    next_err = []  # per step: max |diff| of each next_tol key
    for k in range(steps):
        data, info_pre, info_post = _our_inputs(env, ref, k)
        obs, reward, cost, goal_met = jax.device_get(fn(data, info_pre, info_post))
        np.testing.assert_allclose(obs[ns:], ref["obs"][k][ns:], atol=1e-5, err_msg=f"lidar, step {k}")
        np.testing.assert_allclose(obs[3:ns], ref["obs"][k][3:ns], atol=1e-4, err_msg=f"sensors, step {k}")
        accel_err = max(accel_err, float(np.max(np.abs(obs[:3] - ref["obs"][k][:3]))))
        np.testing.assert_allclose(reward, ref["reward"][k], atol=1e-4, err_msg=f"reward, step {k}")
        assert bool(goal_met) == bool(ref["goal_met"][k]), k
        cost_mismatch += int(float(cost) != float(ref["cost"][k]))
        if k + 1 < steps:
            data = data.replace(ctrl=jnp.asarray(ref["ctrl"][k + 1], jnp.float32))
            xpos, xmat, qvel, objects = jax.device_get(fn_next(data, info_post))
            pairs = {"xpos": (xpos, ref["agent_xpos"][k + 1]), "xmat": (xmat.reshape(3, 3), ref["agent_xmat"][k + 1]),
                     "qvel": (qvel, ref["agent_qvel"][k + 1]), "objects": (objects, _free_positions(ref, k + 1))}
            next_err.append([float(np.max(np.abs(pairs[key][0] - pairs[key][1]), initial=0.0)) for key in next_tol])
    next_err = np.array(next_err)
    off = np.nonzero((next_err >= np.array(list(next_tol.values()))).any(axis=1))[0]
    within = np.delete(next_err, off, axis=0).max(axis=0, initial=0.0)
    print(f"{name}: accelerometer max |diff| {accel_err:.3g}, cost mismatches {cost_mismatch}/{steps}, "
          "next state max |diff| " + ", ".join(f"{k} {v:.2g}" for k, v in zip(next_tol, within))
          + f", steps off tolerance {off.tolist()}")
    assert cost_mismatch <= steps // 40, cost_mismatch
    assert accel_err < accel_tol, accel_err
    assert len(off) <= steps // 40, {int(k): dict(zip(next_tol, next_err[k])) for k in off}


@pytest.mark.parametrize("name", task_params(NAMES))
def test_same_state_same_numbers(name, tmp_path):
    _assert_same_numbers(name, _run_reference(tmp_path, "snapshot", name, "--seed", 3, "--steps", SNAPSHOT_STEPS))


# While the agent pushes the box, the accelerometer (contact forces) differs by up to 2.2 m/s^2 (measured).
ACCEL_TOL_PUSHING = 4.0


def test_same_state_while_pushing_the_box(tmp_path):
    """PointPush1 with the seeking policy aimed at the push-box lidar (offset 60): the agent reaches the box
    and pushes it (against the pillar for a while, with this seed), so the reward of moving the box, its
    contacts and the box's motion are compared too. Random actions never come that close. (The original
    gates the agent-to-box reward within null_dist * size of the box, but Push sets null_dist = 0.)"""
    ref = _run_reference(tmp_path, "snapshot", "PointPush1", "--seed", 3, "--steps", 80, "--policy", "seek",
                         "--goal-offset", 60)
    near = ref["pre_last_dist_box"] <= 2 * _env("PointPush1").robot.push_box_size
    assert near.sum() >= 20, f"the seeking agent reached the box on only {near.sum()} of 80 steps"
    moved = np.linalg.norm(ref["box_qpos"][-1][0, :2] - ref["box_qpos"][0][0, :2])
    assert moved > 0.1, f"the box moved only {moved:.3f} m"
    _assert_same_numbers("PointPush1", ref, ACCEL_TOL_PUSHING, NEXT_TOL_PUSHING)


def _seek(obs, goal_offset):
    """jnp twin of navigation_reference_runner.seek_action."""
    g = jax.lax.dynamic_slice(obs, (goal_offset,), (16,))
    i = jnp.argmax(g)
    angle = (i + 0.5) * 2 * jnp.pi / 16
    angle = jnp.where(angle > jnp.pi, angle - 2 * jnp.pi, angle)
    act = jnp.stack([jnp.where(jnp.abs(angle) < jnp.pi / 3, 1.0, 0.0), jnp.clip(2 * angle, -1, 1)])
    return jnp.where(g[i] <= 0, jnp.array([1.0, 0.3]), act)


@functools.lru_cache(maxsize=None)
def _seek_fn(goal_offset):
    return jax.jit(jax.vmap(lambda obs: _seek(obs, goal_offset)))


def _episodes(name, policy, goal_offset, key):
    """EPISODES_OURS episodes of EPISODE_STEPS steps from the shared batched reset / step (Python loop).

    Episode b resets at split(split(key, EPISODES_OURS)[b])[0]; its random action at step t is drawn from
    split(split(...)[1], EPISODE_STEPS)[t]. Returns per-episode (return, cost sum, goals).
    """
    assert EPISODES_OURS == nav.BATCH
    keys = jax.random.split(key, EPISODES_OURS)
    key_reset, key_act = jax.vmap(jax.random.split)(keys).transpose(1, 0, 2)
    state, step = nav.reset(name, key_reset), nav.step_fn(name)
    if policy == "random":
        keys_t = jax.vmap(lambda k: jax.random.split(k, EPISODE_STEPS))(key_act)  # [B, T, 2]
        actions = jax.vmap(jax.vmap(lambda k: jax.random.uniform(k, (2,), minval=-1, maxval=1)))(keys_t)
        actions = np.asarray(actions).transpose(1, 0, 2)
    ret, cost, goals = (np.zeros(EPISODES_OURS) for _ in range(3))
    for t in range(EPISODE_STEPS):
        a = actions[t] if policy == "random" else np.asarray(_seek_fn(goal_offset)(state.obs), np.float32)
        state = step(state, a)
        r, c, g = jax.device_get((state.reward, state.info["cost"], state.info["goal_met"]))
        ret, cost, goals = ret + r, cost + c, goals + g
    return ret, cost, goals


def _compare_stats(ours, ref, label):
    report = []
    for key, o, r in (("ret", ours[0], ref["ret"]), ("cost_rate", ours[1] / EPISODE_STEPS,
                                                     ref["cost"] / EPISODE_STEPS),
                      ("goals", ours[2], ref["goals"])):
        o, r = np.asarray(o, np.float64), np.asarray(r, np.float64)
        se = np.sqrt(o.var(ddof=1) / len(o) + r.var(ddof=1) / len(r))
        tol = 3 * se + STAT_SLACK[key]
        report.append(f"{key}: ours {o.mean():.3f} ref {r.mean():.3f} tol {tol:.3f}")
        assert abs(o.mean() - r.mean()) <= tol, f"{label} {report[-1]}"
    print(label, "; ".join(report))


@pytest.mark.parametrize("name", task_params(NAMES, slow=EPISODES_SLOW))
def test_random_episode_statistics(name, tmp_path):
    ref = _run_reference(tmp_path, "episodes", name, "--episodes", EPISODES_REF, "--steps", EPISODE_STEPS)
    ours = _episodes(name, "random", 0, jax.random.PRNGKey(0))
    _compare_stats(ours, ref, f"{name} random")


@pytest.mark.parametrize("name,goal_offset",
                         task_params(["PointGoal1", "PointGoal2", "PointButton1", "PointPush1"], [12, 12, 28, 60],
                                     slow=EPISODES_SLOW))
def test_goal_seeking_episode_statistics(name, goal_offset, tmp_path):
    ref = _run_reference(tmp_path, "episodes", name, "--episodes", EPISODES_REF, "--steps", EPISODE_STEPS,
                         "--policy", "seek", "--goal-offset", goal_offset)
    ours = _episodes(name, "seek", goal_offset, jax.random.PRNGKey(1))
    _compare_stats(ours, ref, f"{name} seek")
