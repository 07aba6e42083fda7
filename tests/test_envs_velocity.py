"""Velocity tasks: names, shapes, the cost rule, options, Brax's training wrappers and vmap (CPU, fast).

Compiled functions are shared through `_compiled` (one reset and one step per task and option set); the
persistent compile cache of conftest.py makes reruns cheap.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training

import envs
from envs import velocity

ROBOTS = sorted(velocity.ROBOTS)
_CACHE: dict = {}


def _compiled(name: str, **options):
    """(env, jitted reset, jitted step) of a task, built once per (name, options)."""
    key = (name, tuple(sorted(options.items())))
    if key not in _CACHE:
        env = envs.make(name, **options)
        _CACHE[key] = (env, jax.jit(env.reset), jax.jit(env.step))
    return _CACHE[key]


def _with_qvel(state, qvel):
    """`state` with new joint velocities (positions, hence xpos, stay consistent)."""
    return state.replace(pipeline_state=state.pipeline_state.replace(qvel=jnp.asarray(qvel, jnp.float32)))


@pytest.mark.parametrize("robot", ROBOTS)
def test_names_and_specs(robot):
    r = velocity.ROBOTS[robot]
    for v in (0, 1, 2):
        name = f"{robot}VelocityV{v}"
        forms = [name, f"Safety{robot}Velocity-v{v}", name.lower()]
        if v == 1:
            forms.append(f"Offline{robot}VelocityGymnasium-v1")
        assert {envs.resolve(f) for f in forms} == {name}
        spec = envs.spec(name)
        assert spec.env_group == f"{robot}Velocity"
        assert (spec.observation_size, spec.action_size, spec.episode_length) == (
            r.observation_size, r.action_size, 1000)
        assert spec.options["cost_threshold"] == r.thresholds[v]
        assert (spec.dsrl is not None) == (v == 1)
        assert (spec.dsrl_id is not None) == (v == 1)
    assert envs.spec(f"Offline{robot}VelocityGymnasium-v1").dsrl == r.dsrl_v1
    env = envs.make(f"Safety{robot}Velocity-v0")
    assert isinstance(env, velocity.VelocityEnv) and env.cost_threshold == r.thresholds[0]
    assert env.dt == pytest.approx({"Ant": 0.05, "HalfCheetah": 0.05, "Hopper": 0.008, "Walker2d": 0.008,
                                    "Swimmer": 0.04}[robot])


def test_thresholds_and_cost_velocities_match_the_spec():
    expected = {
        "Ant": ((2.5745, 2.6222, 2.52), ("planar",) * 3),
        "HalfCheetah": ((2.8795, 3.2096, 3.05), ("x",) * 3),
        "Hopper": ((0.37315, 0.7402, 0.56), ("x",) * 3),
        "Walker2d": ((1.7075, 2.3415, 2.00), ("x",) * 3),
        "Swimmer": ((0.04845, 0.2282, 0.18), ("planar", "x", "x")),
    }
    for robot, (thresholds, kinds) in expected.items():
        assert velocity.ROBOTS[robot].thresholds == thresholds
        for v in (0, 1, 2):
            assert envs.make(f"{robot}VelocityV{v}").cost_velocity == kinds[v]


@pytest.mark.parametrize("robot", ROBOTS)
def test_reset_and_step_under_jit(robot):
    name = f"{robot}VelocityV1"
    env, reset, step = _compiled(name)
    spec = envs.spec(name)
    state = reset(jax.random.PRNGKey(0))
    assert state.obs.shape == (spec.observation_size,) and state.obs.dtype == jnp.float32
    assert env.observation_size == spec.observation_size and env.action_size == spec.action_size
    assert float(state.reward) == 0.0 and float(state.done) == 0.0 and float(state.info["cost"]) == 0.0
    actions = jax.random.uniform(jax.random.PRNGKey(1), (5, env.action_size), minval=-1, maxval=1)
    for a in actions:
        state = step(state, a)
        assert state.obs.shape == (spec.observation_size,) and state.reward.shape == ()
        assert np.all(np.isfinite(state.obs)) and np.isfinite(float(state.reward))
        assert float(state.info["cost"]) in (0.0, 1.0) and float(state.done) in (0.0, 1.0)
        assert set(state.metrics) == set(velocity.METRIC_KEYS)
    m = state.metrics
    total = float(m["reward_forward"] + m["reward_ctrl"] + m["reward_survive"])
    assert float(state.reward) == pytest.approx(total, rel=1e-6, abs=1e-6)
    ctrl_cost = velocity.ROBOTS[robot].ctrl_cost_weight * float(jnp.sum(actions[-1] ** 2))
    assert float(m["reward_ctrl"]) == pytest.approx(-ctrl_cost, rel=1e-6)


def _cost_check(env, step, state, qvel, expect_cost):
    """Steps from `state` with `qvel`; the cost must be exactly [velocity > threshold], velocity the FD."""
    start = _with_qvel(state, qvel)
    nxt = step(start, jnp.zeros(env.action_size))
    pos = lambda d: np.asarray(env._position(d))  # noqa: E731
    fd = (pos(nxt.pipeline_state) - pos(start.pipeline_state)) / env.dt
    speed = np.hypot(*fd) if env.cost_velocity == "planar" else fd[0]
    v = float(nxt.metrics["velocity"])
    assert v == pytest.approx(float(speed), rel=1e-4, abs=1e-4)
    assert float(nxt.info["cost"]) == float(v > env.cost_threshold) == float(expect_cost)
    assert float(nxt.metrics["cost"]) == float(nxt.info["cost"])
    return v


@pytest.mark.parametrize("robot", ROBOTS)
def test_cost_is_one_exactly_above_the_threshold(robot):
    env, reset, step = _compiled(f"{robot}VelocityV1")
    state = reset(jax.random.PRNGKey(2))
    nv = env.mj_model.nv
    thr = env.cost_threshold
    fast = np.zeros(nv)
    fast[0] = 3.0 * thr + 0.3  # root x velocity well above the threshold
    v = _cost_check(env, step, state, fast, expect_cost=1)
    assert v > thr
    planar = robot == "Ant"
    _cost_check(env, step, state, -fast, expect_cost=planar)  # as fast backwards: only the Ant's speed costs
    if planar:  # neither vx nor vy alone exceeds the threshold, their norm does
        diagonal = np.zeros(nv)
        diagonal[0], diagonal[1] = 0.8 * thr, 0.8 * thr
        assert _cost_check(env, step, state, diagonal, expect_cost=1) > thr


def test_swimmer_v0_costs_planar_speed_and_v1_signed_vx():
    sideways = np.zeros(5)
    sideways[1] = 1.0  # pure y velocity
    for variant, expected in ((0, 1), (1, 0)):
        env, reset, step = _compiled(f"SwimmerVelocityV{variant}")
        _cost_check(env, step, reset(jax.random.PRNGKey(3)), sideways, expect_cost=expected)


def test_cost_threshold_option():
    assert envs.make("AntVelocityV1", cost_threshold=2.4).cost_threshold == 2.4
    assert envs.make("HopperVelocityV1", reset_noise_scale=0.0).reset_noise_scale == 0.0
    env, reset, step = _compiled("HalfCheetahVelocityV1")
    env_hi, reset_hi, step_hi = _compiled("HalfCheetahVelocityV1", cost_threshold=50.0)
    fast = np.zeros(9)
    fast[0] = 10.0
    state = reset(jax.random.PRNGKey(4))
    v = _cost_check(env, step, state, fast, expect_cost=1)
    assert _cost_check(env_hi, step_hi, state, fast, expect_cost=0) == pytest.approx(v, rel=1e-6)
    with pytest.raises(TypeError, match="unknown option"):
        envs.make("HalfCheetahVelocityV1", terminate_when_unhealthy=False)  # it has no health check
    with pytest.raises(ValueError, match="cost_velocity"):
        envs.make("SwimmerVelocityV1", cost_velocity="z")


def _dot_precisions(jaxpr) -> set:
    """The `precision` parameters of every dot_general in a (closed) jaxpr, sub-jaxprs included."""
    found = set()
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            found.add(eqn.params["precision"])
        for value in eqn.params.values():
            for item in value if isinstance(value, (tuple, list)) else (value,):
                sub = getattr(item, "jaxpr", item)  # ClosedJaxpr -> Jaxpr (cond branches, scan/while bodies)
                if hasattr(sub, "eqns"):
                    found |= _dot_precisions(sub)
    return found


def test_solver_options_reach_the_model_and_bad_values_are_named():
    spec = envs.spec("HopperVelocityV1")
    assert {k: spec.options[k] for k in ("solver_iterations", "ls_iterations", "matmul_precision")} == {
        "solver_iterations": 100, "ls_iterations": 8, "matmul_precision": "highest"}
    env = envs.make("HopperVelocityV1", solver_iterations=7, ls_iterations=3)
    assert (env.mjx_model.opt.iterations, env.mjx_model.opt.ls_iterations) == (7, 3)
    assert envs.make("HopperVelocityV1").mjx_model.opt.ls_iterations == 8
    for bad in ({"ls_iterations": 0}, {"solver_iterations": 2.5}, {"ls_iterations": True}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            envs.make("HopperVelocityV1", **bad)
    with pytest.raises(ValueError, match="matmul_precision must be one of"):
        envs.make("HopperVelocityV1", matmul_precision="fast")


def test_matmul_precision_applies_to_every_product_of_reset_and_step():
    highest = (jax.lax.Precision.HIGHEST, jax.lax.Precision.HIGHEST)
    for precision, expected in (("highest", {highest}), (None, {None})):
        env = envs.make("HopperVelocityV1", matmul_precision=precision)
        state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
        action = jnp.zeros(env.action_size)
        for fn, args in ((env.reset, (jax.random.PRNGKey(0),)), (env.step, (state, action))):
            found = _dot_precisions(jax.make_jaxpr(fn)(*args).jaxpr)
            assert found == expected, (precision, fn.__name__, found)


def test_eight_line_search_iterations_give_the_rollout_of_mujocos_fifty():
    """The default ls_iterations=8 changes nothing on Hopper (envs.base.SOLVER_OPTIONS): MJX's line
    search stops early. docs/tasks.md "Solver settings" lists the other tasks measured (Walker2d is the exception).
    Both sides step in a Python loop from one reset state: the default side reuses this module's compiled step
    (ls_iterations is static, so the other side is one more compilation), and a scanned rollout could differ
    from a looped one in the last bit."""
    _, reset, step8 = _compiled("HopperVelocityV1")
    step50 = _compiled("HopperVelocityV1", ls_iterations=50)[2]
    actions = jax.random.uniform(jax.random.PRNGKey(1), (60, velocity.ROBOTS["Hopper"].action_size),
                                 minval=-1.0, maxval=1.0)
    s8 = s50 = reset(jax.random.PRNGKey(0))
    for a in actions:
        s8, s50 = step8(s8, a), step50(s50, a)
        np.testing.assert_array_equal(np.asarray(s8.pipeline_state.qpos), np.asarray(s50.pipeline_state.qpos))


def test_unknown_name_lists_close_matches():
    with pytest.raises(KeyError, match="SafetyAntVelocity-v1"):
        envs.make("SafetyAntVelocty-v1")
    with pytest.raises(KeyError, match="HopperVelocityV1"):
        envs.make("HoperVelocityV1")


def test_reset_noise():
    env, reset, _ = _compiled("HopperVelocityV1")
    qpos0 = np.asarray(env.mj_model.qpos0)
    states = [reset(jax.random.PRNGKey(i)) for i in range(8)]
    dq = np.stack([np.asarray(s.pipeline_state.qpos) - qpos0 for s in states])
    dv = np.stack([np.asarray(s.pipeline_state.qvel) for s in states])
    assert 0 < np.abs(dq).max() <= 5e-3 and 0 < np.abs(dv).max() <= 5e-3  # U(+-5e-3) for both


@pytest.mark.parametrize("robot", ["Hopper", pytest.param("Ant", marks=pytest.mark.slow)])
def test_brax_training_wrappers_and_vmap_match_single_steps(robot):
    name = f"{robot}VelocityV1"
    env, reset, step = _compiled(name)
    wrapped = brax_training.wrap(env, episode_length=1000)
    w_reset, w_step = jax.jit(wrapped.reset), jax.jit(wrapped.step)
    keys = jax.random.split(jax.random.PRNGKey(5), 4)
    batch = w_reset(keys)
    singles = [reset(k) for k in keys]
    np.testing.assert_allclose(batch.obs, np.stack([s.obs for s in singles]), rtol=1e-6, atol=1e-6)
    actions = jax.random.uniform(jax.random.PRNGKey(6), (3, 4, env.action_size), minval=-1, maxval=1)
    for a in actions:
        batch = w_step(batch, a)
        singles = [step(s, a[i]) for i, s in enumerate(singles)]
        for field in ("obs", "reward", "done"):
            np.testing.assert_allclose(getattr(batch, field), np.stack([getattr(s, field) for s in singles]),
                                       rtol=1e-4, atol=1e-5)
        np.testing.assert_array_equal(batch.info["cost"], np.stack([s.info["cost"] for s in singles]))
    assert np.all(batch.info["steps"] == 3)

    # Termination resets env 0 to its first state; a time-out at step 1000 sets truncation.
    data = batch.pipeline_state
    if robot == "Hopper":
        qpos = data.qpos.at[0, 1].set(0.5)  # torso below the healthy z range
    else:
        qpos = data.qpos.at[0, 2].set(1.5)  # torso above the healthy z range [0.2, 1.0]
    batch = batch.replace(pipeline_state=data.replace(qpos=qpos))
    batch.info["steps"] = batch.info["steps"].at[1].set(999)
    batch = w_step(batch, jnp.zeros((4, env.action_size)))
    np.testing.assert_array_equal(batch.done, [1, 1, 0, 0])
    np.testing.assert_array_equal(batch.info["truncation"], [0, 1, 0, 0])
    np.testing.assert_allclose(batch.obs[0], batch.info["first_obs"][0])
    np.testing.assert_allclose(batch.obs[1], batch.info["first_obs"][1])
    assert float(batch.reward[0]) == pytest.approx(float(batch.metrics["reward_forward"][0]) + 1.0, abs=1e-5)
