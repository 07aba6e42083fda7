"""Our MJX velocity tasks against the original Safety-Gymnasium, run in its own venv in a subprocess.

Reference: safety-gymnasium 1.0.0 on gymnasium 0.28.1 and mujoco 2.3.3, installed by
`bash ../shared/tools/reference-safety-gymnasium.sh /tmp/sg-ref`; interpreter $SAFETY_GYM_REF_PYTHON (default
/tmp/sg-ref/bin/python). Inputs and outputs travel as .npz files (numeric arrays only, no pickle), see
tests/velocity_reference_runner.py. Per robot (V1 task), from the same initial qpos/qvel and actions:

1. float64 (in a subprocess with JAX_ENABLE_X64=1, tests/velocity_mjx_runner.py), the first 25 env steps of
   a random-action episode, all five robots (Ant and Hopper by default, the others with --slow): obs and reward within rtol 1e-7 / atol 1e-8
   (we see ~1e-12), cost and termination equal.
   Actions U(-1.2, 1.2): out-of-range entries check the clipping and the control cost of the raw action.
2. float32 (what training runs), the first 10 steps of the same episode: rtol 1e-3 / atol 2e-4
   (float32 rounding is amplified by contacts: ~1e-5 for Hopper, Swimmer, Ant; ~1e-4 for Walker2d).
3. float32 episodes (<= 1000 steps) of an open-loop sinusoidal gait from 3 start states: mean return,
   length, cost rate at the task threshold and at the reference gait's median cost velocity (so that costs
   occur) within 5% of the reference (absolute floors for near-zero values: return 5, length 1, cost rates
   0.005 / 0.01; and at least 3 standard errors, which only matters for the chaotic Ant).
4. float32 random-action episodes (2): trajectories are chaotic (even float64 runs part after ~100 steps
   for the Ant and the HalfCheetah; so does the reference from a start state moved by 1e-6), so each
   statistic must lie within the range of 8 such perturbed reference runs (plus the unperturbed one),
   widened on each side by half that range or 5%, whichever is larger; for the Ant and the HalfCheetah, a
   majority of our own runs from the same 9 start states must.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import velocity
from velocity_mjx_runner import run_episodes

REF_PYTHON = os.environ.get("SAFETY_GYM_REF_PYTHON", "/tmp/sg-ref/bin/python")
RUNNER = pathlib.Path(__file__).with_name("velocity_reference_runner.py")
MJX64_RUNNER = pathlib.Path(__file__).with_name("velocity_mjx_runner.py")
pytestmark = [
    pytest.mark.reference,
    pytest.mark.skipif(
        not os.path.exists(REF_PYTHON),
        reason=f"reference Safety-Gymnasium venv not found at {REF_PYTHON}: install it with "
        "`bash ../shared/tools/reference-safety-gymnasium.sh /tmp/sg-ref` or set SAFETY_GYM_REF_PYTHON",
    ),
]

ROBOTS = sorted(velocity.ROBOTS)
HORIZON = 1000
F64_STEPS, F32_STEPS = 25, 10
N_PERTURBED = 8  # reference copies of each random episode, start qpos moved by 1e-6
N_GAIT = 3  # gait episodes (from 3 start states) per robot
# Robots whose random-action episodes part after ~100 steps (float64 runs included): ours also runs the
# reference's N_PERTURBED moved start states, and the spreads are compared (test 4 in the module docstring).
CHAOTIC = ("Ant", "HalfCheetah")
# Open-loop gaits a_j(t) = clip(amp * sin(2 pi t / period + phase_j), -1, 1), found by a small cross-entropy
# search on C MuJoCo for forward speed and survival (the Ant's also for a small spread of its return over
# perturbed start states): (period in env steps, amp, phases).
GAITS = {
    "Ant": (5.135, 0.2, (-2.05, 4.89, -4.157, 1.325, -0.515, -3.826, 1.48, 0.914)),
    "HalfCheetah": (9.43, 0.546, (-1.762, 1.157, -0.237, -1.208, -1.62, -1.765)),
    "Hopper": (3.0, 0.2, (-0.6, 1.098, 3.031)),
    "Swimmer": (26.33, 1.0, (5.962, 2.891)),
    "Walker2d": (3.208, 0.202, (-0.854, -0.66, -0.351, 2.461, -9.678, -2.646)),
}
_RUNS: dict = {}


def _actions(robot, rng, nu):
    t = np.arange(HORIZON)[:, None]
    period, amp, phase = GAITS[robot]
    gait = np.clip(amp * np.sin(2 * np.pi * t / period + np.asarray(phase)), -1.0, 1.0)
    random = [rng.uniform(-1.2, 1.2, (HORIZON, nu)), rng.uniform(-1.0, 1.0, (HORIZON, nu))]
    return np.stack(random + [gait] * N_GAIT)


def run_reference(workdir, env_id, qpos0, qvel0, actions):
    inp, out = workdir / f"{env_id}_in.npz", workdir / f"{env_id}_out.npz"
    np.savez(inp, env_id=np.str_(env_id), qpos0=qpos0, qvel0=qvel0, actions=actions)
    proc = subprocess.run([REF_PYTHON, str(RUNNER), str(inp), str(out)], capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    with np.load(out, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def _qpos_qvel(states):
    return (np.stack([np.asarray(s.pipeline_state.qpos, np.float64) for s in states]),
            np.stack([np.asarray(s.pipeline_state.qvel, np.float64) for s in states]))


def _runs(robot, workdir):
    """Reference and float32 runs of one robot's V1 task from our reset states (computed once per session).

    Episodes 0, 1: random actions; 2 ... 2 + N_GAIT - 1: the gait. The reference also runs N_PERTURBED copies
    of episodes 0 and 1 whose start qpos is moved by 1e-6 * N(0, 1) (its episodes 2 + N_GAIT ...): their
    spread is the reference's own sensitivity to its start state (chaos).
    """
    if robot not in _RUNS:
        name = f"{robot}VelocityV1"
        env = envs.make(name)
        seed = ROBOTS.index(robot)
        reset = jax.jit(env.reset)  # the same compiled reset as tests/test_envs_velocity.py (persistent cache)
        states = [reset(k) for k in jax.random.split(jax.random.PRNGKey(seed), 2 + N_GAIT)]
        qpos0, qvel0 = _qpos_qvel(states)
        rng = np.random.default_rng(seed)
        actions = _actions(robot, rng, env.action_size)
        copies = np.repeat([0, 1], N_PERTURBED)
        moved = qpos0[copies] + 1e-6 * rng.standard_normal((len(copies), qpos0.shape[1]))
        ref_qpos, ref_qvel = np.concatenate([qpos0, moved]), np.concatenate([qvel0, qvel0[copies]])
        ref_actions = np.concatenate([actions, actions[copies]])
        ref = run_reference(workdir, envs.spec(name).safety_gym_id, ref_qpos, ref_qvel, ref_actions)
        if env.cost_velocity == "planar":
            ref["velocity"] = np.hypot(ref["x_velocity"], ref["y_velocity"])
        else:
            ref["velocity"] = ref["x_velocity"]
        step = jax.jit(env.step)
        ours = run_episodes(env, step, states, actions)
        if robot in CHAOTIC:  # our own copies from the reference's moved start states: ours' spread
            state_at = jax.jit(env.state_at)
            moved_states = [state_at(jnp.asarray(q, jnp.float32), jnp.asarray(v, jnp.float32))
                            for q, v in zip(moved, qvel0[copies])]
            moved_runs = run_episodes(env, step, moved_states, actions[copies])
            ours = {k: np.concatenate([ours[k], moved_runs[k]]) for k in ours}  # episodes numbered as ref's
        _RUNS[robot] = (env, qpos0, qvel0, actions, ref, ours)
    return _RUNS[robot]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("velocity_reference")


def _assert_steps_match(ours, ref, steps, rtol, atol):
    n = min(steps, int(ref["length"][0]))
    np.testing.assert_allclose(ours["obs"][0, : n + 1], ref["obs"][0, : n + 1], rtol=rtol, atol=atol)
    np.testing.assert_allclose(ours["reward"][0, :n], ref["reward"][0, :n], rtol=rtol, atol=atol)
    np.testing.assert_array_equal(ours["cost"][0, :n], ref["cost"][0, :n])
    np.testing.assert_array_equal(ours["terminated"][0, :n], ref["terminated"][0, :n])
    return n


def run_ours_float64(workdir, task, qpos0, qvel0, actions):
    """Our task in float64, in a fresh process (tests/velocity_mjx_runner.py, JAX_ENABLE_X64=1)."""
    inp, out = workdir / f"{task}_mjx64_in.npz", workdir / f"{task}_mjx64_out.npz"
    np.savez(inp, task=np.str_(task), qpos0=qpos0, qvel0=qvel0, actions=actions)
    env = {**os.environ, "JAX_ENABLE_X64": "1"}
    proc = subprocess.run([sys.executable, str(MJX64_RUNNER), str(inp), str(out)], capture_output=True, text=True,
                          timeout=1800, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    with np.load(out, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


# float64 in a fresh process compiles each model again (40-80 s on 2 cores, Ant 120-260 s in CI): Hopper
# (a foot-ground contact) by default, the other four with --slow; Ant's float32 steps stay in the default run.
F64_DEFAULT = ("Hopper",)


@pytest.mark.parametrize("robot", [r if r in F64_DEFAULT else pytest.param(r, marks=pytest.mark.slow) for r in ROBOTS])
def test_float64_steps_match_reference(robot, workdir):
    _, qpos0, qvel0, actions, ref, _ = _runs(robot, workdir)
    ours = run_ours_float64(workdir, f"{robot}VelocityV1", qpos0[:1], qvel0[:1], actions[:1, :F64_STEPS])
    n = _assert_steps_match(ours, ref, F64_STEPS, rtol=1e-7, atol=1e-8)
    assert n == F64_STEPS or ref["terminated"][0, n - 1]


@pytest.mark.parametrize("robot", ROBOTS)
def test_float32_steps_match_reference(robot, workdir):
    _, _, _, _, ref, ours = _runs(robot, workdir)
    _assert_steps_match(ours, ref, F32_STEPS, rtol=1e-3, atol=2e-4)


def _episode_stats(run, episodes, tau):
    """Per-episode return, length, cost rate (task threshold) and rate of velocity > tau."""
    stats = {}
    for e in episodes:
        steps = np.isfinite(run["reward"][e])
        stats[e] = dict(
            ret=float(np.sum(run["reward"][e][steps])),
            length=float(run["length"][e]),
            cost_rate=float(np.mean(run["cost"][e][steps])),
            rate_above_median=float(np.mean(run["velocity"][e][steps] > tau)),
        )
    return stats


ABS_FLOORS = dict(ret=5.0, length=1.0, cost_rate=0.005, rate_above_median=0.01)  # tolerances near zero


@pytest.mark.parametrize("robot", ROBOTS)
def test_gait_episode_statistics_match_reference(robot, workdir):
    """The open-loop gait from N_GAIT start states: mean return, length and cost rates agree within 5%.

    The Ant stays chaotic on its gait (its rate above the median speed moves by ~0.05 between start states
    1e-6 apart, in the reference as in ours), so the bound is also at least 3 standard errors of the
    difference of the two means.
    """
    _, _, _, _, ref, ours = _runs(robot, workdir)
    gait = list(range(2, 2 + N_GAIT))
    tau = float(np.nanmedian(ref["velocity"][gait]))  # the gait's median speed: about half its steps cost
    a, b = _episode_stats(ours, gait, tau), _episode_stats(ref, gait, tau)
    bad = {}
    for k, floor in ABS_FLOORS.items():
        x, y = np.array([a[e][k] for e in gait]), np.array([b[e][k] for e in gait])
        se = np.sqrt((x.var(ddof=1) + y.var(ddof=1)) / N_GAIT)
        if abs(x.mean() - y.mean()) > max(0.05 * abs(y.mean()), floor, 3 * se):
            bad[k] = (x.mean(), y.mean(), 3 * se)
        print(f"{robot} gait {k}: ours {x.mean():.4g} reference {y.mean():.4g} (3 s.e. {3 * se:.3g})")
    assert not bad, f"{robot} gait, ours vs reference (mean, mean, 3 s.e.): {bad}; ours {a}, reference {b}"


@pytest.mark.parametrize("robot", ROBOTS)
def test_random_episode_statistics_within_reference_spread(robot, workdir):
    """Random-action episodes are chaotic (float64 runs of both part after ~100 steps for the Ant and the
    HalfCheetah), so each of our episodes must lie within the range of the reference's own perturbed copies
    of it (N_PERTURBED + 1 runs), widened on each side by half that range or 5%, whichever is larger. For
    the CHAOTIC robots one run of ours is one draw of that chaos (the Ant's episode 1 lasts 89-209 steps in
    the 9 reference copies, and 1,000 in ours when XLA compiles at another optimisation level, which moves
    the last bits): a majority of our 9 copies from the same moved start states must lie within it."""
    _, _, _, _, ref, ours = _runs(robot, workdir)
    tau = float(np.nanmedian(ref["velocity"][:2]))
    ref_stats = _episode_stats(ref, range(len(ref["length"])), tau)
    ours_stats = _episode_stats(ours, range(len(ours["length"])), tau)
    first = 2 + N_GAIT
    bad = {}
    for e in (0, 1):
        copies = [e] + [i for i in range(first, len(ref["length"])) if (i - first) // N_PERTURBED == e]
        cloud, mine = [ref_stats[i] for i in copies], [ours_stats[i] for i in copies if i in ours_stats]
        for k, floor in ABS_FLOORS.items():
            lo, hi = min(c[k] for c in cloud), max(c[k] for c in cloud)
            slack = max(0.5 * (hi - lo), 0.05 * max(abs(lo), abs(hi)), floor)
            inside = [lo - slack <= m[k] <= hi + slack for m in mine]
            print(f"{robot} random episode {e} {k}: ours {[round(m[k], 4) for m in mine]} "
                  f"reference [{lo:.4g}, {hi:.4g}]")
            if 2 * sum(inside) < len(inside):  # a majority of our 9 copies, or the one run of the others
                bad[(e, k)] = ([m[k] for m in mine], (lo, hi))
    assert not bad, f"{robot}: ours outside the reference's spread: {bad}"


def test_swimmer_v0_planar_cost_matches_reference(workdir):
    """Swimmer-v0 costs the planar speed (v1 the signed vx): compare 10 float32 steps with side motion."""
    env = envs.make("SwimmerVelocityV0")
    state = jax.jit(env.reset)(jax.random.PRNGKey(7))
    data = state.pipeline_state
    state = state.replace(pipeline_state=data.replace(qvel=data.qvel.at[1].set(-0.3)))  # sideways drift
    qpos0, qvel0 = _qpos_qvel([state])
    actions = np.random.default_rng(7).uniform(-1, 1, (1, F32_STEPS, env.action_size))
    ref = run_reference(workdir, "SafetySwimmerVelocity-v0", qpos0, qvel0, actions)
    ours = run_episodes(env, jax.jit(env.step), [state], actions, max_steps=F32_STEPS)
    _assert_steps_match(ours, ref, F32_STEPS, rtol=1e-3, atol=2e-4)
    assert ref["cost"][0].sum() > 0 and (ref["x_velocity"][0] < env.cost_threshold).any()
