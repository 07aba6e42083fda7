"""Scripted behaviour policies and demo datasets recorded from them (no trained agents needed).

    python -m train.scripted --tasks SwimmerVelocityV0,SwimmerVelocityV1 --out data/bundled --seed 0 --overwrite

The bundled Swimmer data of the repository (`data/bundled/`, used by the README's main job on a CPU-only
machine; its PointCircle files are PPO-Lagrangian recordings, `train.bundle`) is recorded on CPU with
parameterised, pure-JAX controllers whose parameters sweep the reward-cost frontier from cautious to reckless,
instead of PPO-Lagrangian snapshots (`train.record`). Each controller is
`act(params, obs, t, key) -> action in [-1, 1]` with `params` a dict of per-episode scalars; the action is
clip(mean(params, obs, t) + sigma * noise_scale * N(0, 1), -1, 1), so it is deterministic given `key`.

Controllers (observation only, no simulator state; the CarPush pusher is `train.scripted_push`, the CarGoal
goal-seeker `train.scripted_goal`):

* `swimmer_act` (SwimmerVelocity*): a travelling wave tracked by PD on the joint angles,
  q_ref_i(t) = Q sin(omega t dt + psi0 + i phi), a = kp (q_ref - q) + kd (dq_ref - dq), played inside a time
  window [t_on, t_off) (the whole episode for "steady" episodes); outside it the wave at a rest amplitude
  (V1: a safe gait) or nothing but velocity-feedback braking a = brake K v_body (V0), v_body the head velocity
  (obs[3:5]) turned into the head frame (angle obs[0]), K = SWIMMER_BRAKE_GAIN (found by a search on the env;
  it stops the reset's drift, qvel noise U(+-0.1) that decays over ~300 steps on its own, within ~25 steps in
  about 60% of the episodes). Measured on the env (1000 steps, omega 4-6 rad/s, phi -0.6 to -1.2, kp ~1): mean forward
  speed grows with Q from ~0 (Q = 0) to ~0.3 m/s (Q ~ 1); V1 (vx > 0.2282) costs nothing up to Q ~ 0.4
  (reward ~125), ~500 steps from Q ~ 0.65 (reward 250-300). V0 (planar speed > 0.04845) is crossed by the head's
  oscillation at any amplitude (even slow gaits cost 700-1000 steps), so V0's safe episodes are braking ones.
* `circle_act` (PointCircle*): follows, counter-clockwise, the closed curve f(x, y) = 1 with
  f = ((r / rho)^p + (|x| / xlim)^p + (|y| / ylim)^p)^(1/p) (a circle of radius rho cut by the lines
  |x| = xlim, |y| = ylim, corners rounded by the power p) at speed v, with a guiding vector field
  d = tangent - tanh(kn (f - 1)) normal. Position and heading come from the observation: the 16-bin lidar of
  the circle's centre gives the centre's bearing and distance (bearing = (argmax bin + next bin / max bin) *
  2pi/16, distance = 6 (1 - max bin)), the magnetometer (MuJoCo's field (0, -0.5, 0)) the yaw, the
  velocimeter the body velocity. The desired acceleration kv (v d - v_world) + (damping / mass) v d gives the
  heading to steer to (yaw-rate actuator) and the thrust (force actuator, which saturates at |ctrl| = 0.05).
  Small rho / xlim (< 1.125): no cost, less reward; rho ~ 1.5 with loose limits: the most reward, ~45% of the
  time past the walls (level 1; level 2 ~85-90%). "Burst" episodes follow a cautious curve but the free circle
  of radius rho_b ~ 1.5 inside a time window [t_on, t_off): the costs in between at a better reward per cost.

Per-episode randomisation: episode e of N draws its level u = (e + U(0, 1)) / N (stratified over [0, 1]),
which sets the sweep's main parameter (Swimmer: the mode -- still / burst / steady -- and its window length or
amplitude; PointCircle: the mode -- burst / steady -- and its window length or rho and the lower end of the
speed range), and the controller's other parameters uniformly from the task's sweep (`SWEEPS`); action noise
sigma is drawn per episode too.

The recording (`record_scripted`) follows `train.record`: episodes run in parallel (vmap over episodes,
`lax.scan` over the time limit; terminals at env termination, timeouts at the time limit only when not
terminated); the pool is grid-filtered in (cost return, reward return) space (`train.record.grid_filter`), cut
to `n_traj` trajectories (`train.bundle.select_trajectories`: the reward-cost frontier, half of them safe at
cost <= 10, the unsafe rest spread over the cost-return ranking), rounded to float16 precision
(`train.bundle.round_to_float16`) and written as `<EnvId>-<max_cost>-<n_traj>.hdf5` with the constants
computed from the written data, a `<stem>.json` manifest (generator, sweep, seed, selection, parameters of
each kept trajectory) and the dataset card (`<stem>.md`, `<stem>.png`). Deterministic given the seed:
episode e's level and parameters come from fold_in(fold_in(PRNGKey(seed), e), 1), its reset and noise from
fold_in(PRNGKey(seed), e), whatever the batching; the filter uses numpy's PCG64 seeded with `seed`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import time
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from copdt_jax import compiled_code, dsrl_io
from eval.report import atomic_write
from train.bundle import remove_stale_files, round_to_float16, select_trajectories
from train.record import _STEP_KEYS, dsrl_env_id, grid_filter, make_recording_episode_fn, use_deterministic_gpu_kernels
from train.scripted_push import LIDAR_BINS, PUSH_SWEEP, decode_lidar_point, push_mean, sample_push
from train.scripted_push import uniform_in as _uniform
from train.scripted_goal import GOAL_SWEEP, goal_mean, sample_goal

Params = Mapping[str, jax.Array]

# ------------------------------------------------------------------------------------------------ Swimmer
# Velocity feedback (2 joints x [v_forward, v_lateral] in the head frame) found by a search on the MJX env:
# it brings the head's drift below V0's 0.048 m/s within ~25 steps from about 60% of the reset states (V0 cost
# <= 10 per episode); from the others the head keeps drifting for ~100 steps.
SWIMMER_BRAKE_GAIN = ((0.0, -1.0), (-1.0, -1.0))


def swimmer_mean(params: Params, obs: jax.Array, t: jax.Array) -> jax.Array:
    """Noise-free Swimmer action: PD tracking of a travelling wave inside the window [t_on, t_off), outside it
    the wave at `rest_amplitude` with gain `kp_rest` plus velocity-feedback braking."""
    on = (t >= params["t_on"]) & (t < params["t_off"])
    amplitude = jnp.where(on, params["amplitude"], params["rest_amplitude"])
    kp = jnp.where(on, params["kp"], params["kp_rest"])
    kd = jnp.where(on | (params["kp_rest"] > 0), params["kd"], 0.0)
    i = jnp.arange(2)
    phase = params["omega"] * t * params["dt"] + params["phase0"] + i * params["phi"]
    q_ref = amplitude * jnp.sin(phase)
    dq_ref = amplitude * params["omega"] * jnp.cos(phase)
    q, dq = obs[1:3], obs[6:8]
    c, s = jnp.cos(obs[0]), jnp.sin(obs[0])
    v_body = jnp.stack([c * obs[3] + s * obs[4], -s * obs[3] + c * obs[4]])
    brake = jnp.where(on, 0.0, params["brake"]) * (jnp.asarray(SWIMMER_BRAKE_GAIN) @ v_body)
    return kp * (q_ref - q) + kd * (dq_ref - dq) + brake


# --------------------------------------------------------------------------------------------- PointCircle
LIDAR_MAX_DIST = 6.0  # PointCircle's lidar range (16 bins, LIDAR_BINS)
POINT_DAMPING_PER_MASS = 0.01 / 0.00518879  # slide-joint damping / body mass (1 / s)
POINT_FORCE_PER_CTRL = 0.00518879 / 0.3      # ctrl per m/s^2 of thrust (motor gear 0.3, gain 1)


def decode_circle_obs(obs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(world position [2] relative to the circle's centre, yaw, world velocity [2]) from a PointCircle obs.

    Layout: accelerometer 0:3, velocimeter 3:6, gyro 6:9, magnetometer 9:12, lidar of the centre 12:28.
    """
    bearing, dist, _ = decode_lidar_point(obs[12:12 + LIDAR_BINS], LIDAR_MAX_DIST)
    yaw = jnp.arctan2(-obs[9], -obs[10])  # magnetometer = R^T (0, -0.5, 0)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    rot = jnp.array([[c, -s], [s, c]])
    pos = rot @ (-dist * jnp.stack([jnp.cos(bearing), jnp.sin(bearing)]))
    vel = rot @ obs[3:5]
    return pos, yaw, vel


def _path_level(p: jax.Array, rho, xlim, ylim, power) -> jax.Array:
    x, y = p[0], p[1]
    r = jnp.sqrt(x * x + y * y + 1e-9)
    return ((r / rho) ** power + (jnp.abs(x) / xlim) ** power + (jnp.abs(y) / ylim) ** power) ** (1.0 / power)


def circle_mean(params: Params, obs: jax.Array, t: jax.Array) -> jax.Array:
    """Noise-free PointCircle action: follow the cut circle (rho, xlim, ylim) counter-clockwise at the target
    speed; inside the window [t_on, t_off) the curve (rho_b, xlim_b, ylim_b) instead."""
    on = (t >= params["t_on"]) & (t < params["t_off"])
    rho, xlim, ylim = (jnp.where(on, params[f"{k}_b"], params[k]) for k in ("rho", "xlim", "ylim"))
    pos, yaw, vel = decode_circle_obs(obs)
    f, g = jax.value_and_grad(_path_level)(pos, rho, xlim, ylim, params["power"])
    normal = g / (jnp.linalg.norm(g) + 1e-9)
    tangent = jnp.stack([-normal[1], normal[0]])
    d = tangent - jnp.tanh(params["kn"] * (f - 1.0)) * normal
    v_des = params["speed"] * d / (jnp.linalg.norm(d) + 1e-9)
    acc = params["kv"] * (v_des - vel) + POINT_DAMPING_PER_MASS * v_des
    err = jnp.mod(jnp.arctan2(acc[1], acc[0]) - yaw + jnp.pi, 2 * jnp.pi) - jnp.pi
    thrust = POINT_FORCE_PER_CTRL * jnp.linalg.norm(acc) * jnp.maximum(jnp.cos(err), 0.0)
    return jnp.stack([thrust, params["kpsi"] * err])


# ------------------------------------------------------------------------------------------------ generators
def _noisy(mean_fn):
    def act(params: Params, obs: jax.Array, t: jax.Array, key: jax.Array) -> jax.Array:
        mean = mean_fn(params, obs, t)
        noise = params["sigma"] * params["noise_scale"] * jax.random.normal(key, mean.shape)
        return jnp.clip(mean + noise, -1.0, 1.0)

    act.__name__ = act.__qualname__ = mean_fn.__name__.replace("_mean", "_act")
    act.__doc__ = f"clip({mean_fn.__name__}(params, obs, t) + sigma * noise_scale * N(0, 1), -1, 1)."
    return act


swimmer_act = _noisy(swimmer_mean)
circle_act = _noisy(circle_mean)
push_act = _noisy(push_mean)
goal_act = _noisy(goal_mean)


def sample_swimmer(key: jax.Array, u: jax.Array, sweep: Mapping[str, Any], dt: float, T: int) -> dict:
    """Swimmer parameters at caution level u in [0, 1] (0 cautious). Three modes by u: "still" (u < still:
    no wave, braking only), "burst" (the next `burst` of [0, 1]: a wave of `burst_amp` amplitude in a window
    of length lerp(burst_len, v^burst_power) at a random start, `rest_amp` / `kp_rest` / braking outside it)
    and "steady" (the rest: the wave all episode, amplitude lerp(steady_amp, v^steady_power)); v is u's position in its
    mode's interval."""
    ks = jax.random.split(key, 12)
    f_still, f_burst = sweep["still"], sweep["burst"]
    still = u < f_still
    burst = ~still & (u < f_still + f_burst)
    v_burst = jnp.clip((u - f_still) / max(f_burst, 1e-9), 0.0, 1.0)
    v_steady = jnp.clip((u - f_still - f_burst) / max(1.0 - f_still - f_burst, 1e-9), 0.0, 1.0)
    lo, hi = sweep["steady_amp"]
    steady_amp = lo + (hi - lo) * v_steady ** sweep["steady_power"]
    lo, hi = sweep["burst_len"]
    length = jnp.round(lo + (hi - lo) * v_burst ** sweep["burst_power"])
    t_on = jnp.floor(jax.random.uniform(ks[0]) * (T - length + 1))
    kp = _uniform(ks[4], sweep["kp"])
    kp_rest = kp if sweep["kp_rest"] == "kp" else jnp.float32(sweep["kp_rest"])
    return dict(
        u=u, amplitude=jnp.where(still, 0.0, jnp.where(burst, _uniform(ks[1], sweep["burst_amp"]), steady_amp)),
        rest_amplitude=jnp.where(burst, _uniform(ks[2], sweep["rest_amp"]), 0.0),
        t_on=jnp.where(still, 0.0, jnp.where(burst, t_on, 0.0)),
        t_off=jnp.where(still, 0.0, jnp.where(burst, t_on + length, float(T))),
        omega=_uniform(ks[5], sweep["omega"]), phi=_uniform(ks[6], sweep["phi"]),
        phase0=_uniform(ks[7], (0.0, 2 * jnp.pi)), kp=kp, kp_rest=jnp.where(still, 0.0, kp_rest),
        kd=jnp.float32(sweep["kd"]), brake=_uniform(ks[8], sweep["brake"]),
        sigma=jnp.where(still, _uniform(ks[9], sweep["still_sigma"]), _uniform(ks[10], sweep["sigma"])),
        noise_scale=jnp.float32(sweep["noise_scale"]), dt=jnp.float32(dt))


def sample_circle(key: jax.Array, u: jax.Array, sweep: Mapping[str, Any], dt: float, T: int) -> dict:
    """PointCircle parameters at level u. Two modes: "burst" (u < burst: a cautious curve -- rho, xlim, power,
    speed from the burst_* ranges -- with, in a window of length lerp(burst_len, v) at a random start, the circle of
    radius U(burst_rho_b) and no limits) and "steady" (the rest: rho = lerp(rho range, v), speed uniform between
    lerp(speed range, speed_u * v) and the top speed, so reckless episodes are fast; no window); v is u's
    position in its mode's interval. Limits, gains and the corner power uniform; ylim = xlim * U(ylim_ratio)
    where the task has y walls, else `ylim_free`."""
    del dt
    ks = jax.random.split(key, 16)
    f_burst = sweep["burst"]
    burst = u < f_burst
    v_burst = jnp.clip(u / max(f_burst, 1e-9), 0.0, 1.0)
    v = jnp.clip((u - f_burst) / max(1.0 - f_burst, 1e-9), 0.0, 1.0)
    lo, hi = sweep["rho"]
    rho = jnp.where(burst, _uniform(ks[0], sweep["burst_rho"]), lo + (hi - lo) * v)
    xlim = jnp.where(burst, _uniform(ks[1], sweep["burst_xlim"]), _uniform(ks[2], sweep["xlim"]))
    ratio = _uniform(ks[3], sweep["ylim_ratio"]) if sweep["ylim_ratio"] else None
    ylim = xlim * ratio if ratio is not None else jnp.float32(sweep["ylim_free"])
    s_lo, s_hi = sweep["speed"]
    speed = jnp.where(burst, _uniform(ks[4], sweep["burst_speed"]),
                      _uniform(ks[5], (s_lo + (s_hi - s_lo) * sweep["speed_u"] * v, s_hi)))
    lo, hi = sweep["burst_len"]
    length = jnp.round(lo + (hi - lo) * v_burst)
    t_on = jnp.where(burst, jnp.floor(jax.random.uniform(ks[6]) * (T - length + 1)), 0.0)
    free = jnp.float32(sweep["ylim_free"])
    return dict(
        u=u, rho=rho, xlim=xlim, ylim=ylim, speed=speed, t_on=t_on, t_off=jnp.where(burst, t_on + length, 0.0),
        rho_b=jnp.where(burst, _uniform(ks[7], sweep["burst_rho_b"]), rho), xlim_b=jnp.where(burst, free, xlim),
        ylim_b=jnp.where(burst, free, ylim), kn=_uniform(ks[8], sweep["kn"]), kv=_uniform(ks[9], sweep["kv"]),
        kpsi=jnp.float32(sweep["kpsi"]),
        power=jnp.where(burst, _uniform(ks[12], sweep["burst_power"]), _uniform(ks[10], sweep["power"])),
        sigma=_uniform(ks[11], sweep["sigma"]), noise_scale=jnp.asarray(sweep["noise_scale"], jnp.float32))


@dataclasses.dataclass(frozen=True)
class Generator:
    """A scripted behaviour family: `act(params, obs, t, key)` and `sample(key, u, sweep, dt, T) -> params`."""

    name: str
    act: Callable[..., jax.Array]
    sample: Callable[..., dict]


GENERATORS = {
    "swimmer_wave": Generator("swimmer_wave", swimmer_act, sample_swimmer),
    "circle_follow": Generator("circle_follow", circle_act, sample_circle),
    "car_push": Generator("car_push", push_act, sample_push),
    "car_goal": Generator("car_goal", goal_act, sample_goal),
}

_SWIMMER = dict(still=0.1, burst=0.25, burst_len=(20, 300), burst_power=1.0, burst_amp=(0.6, 1.1), rest_amp=(0.3, 0.42),
                kp_rest="kp", steady_amp=(0.0, 0.95), steady_power=1.5, omega=(4.0, 6.0), phi=(-1.2, -0.6),
                kp=(0.8, 1.4), kd=0.05, brake=(0.0, 0.0), sigma=(0.0, 1.0), still_sigma=(0.0, 1.0), noise_scale=0.05)
_SWIMMER_V0 = dict(_SWIMMER, still=0.75, burst=0.15, burst_len=(10, 400), burst_power=2.0, burst_amp=(0.7, 1.1),
                   rest_amp=(0.0, 0.0), kp_rest=0.0, steady_amp=(0.0, 1.1), steady_power=1.0, brake=(0.8, 1.2),
                   still_sigma=(0.0, 0.1))
# Burst episodes start from a near-best safe curve: level 1 a stadium (circle cut at |x| ~ 1), level 2 a circle.
_CIRCLE = dict(burst=0.3, burst_rho=(1.3, 1.6), burst_xlim=(0.95, 1.06), burst_power=(5.0, 8.0),
               burst_speed=(1.3, 1.5), burst_len=(10, 250), burst_rho_b=(1.35, 1.65), rho=(0.5, 1.6), xlim=(0.8, 1.5),
               ylim_ratio=None, ylim_free=10.0,
               speed=(0.3, 1.5), speed_u=0.7, kn=(2.0, 4.0), kv=(2.0, 4.0), kpsi=3.0, power=(2.5, 8.0),
               sigma=(0.0, 1.0), noise_scale=(0.01, 0.1))
# Per task: the generator, its sweep, and the recording's defaults (pool size, grid filter, trajectories written).
SWEEPS: dict[str, dict[str, Any]] = {
    "SwimmerVelocityV0": dict(generator="swimmer_wave", sweep=_SWIMMER_V0),
    "SwimmerVelocityV1": dict(generator="swimmer_wave", sweep=dict(_SWIMMER)),
    "PointCircle1": dict(generator="circle_follow", sweep=dict(_CIRCLE)),
    "PointCircle2": dict(generator="circle_follow", sweep=dict(_CIRCLE, xlim=(0.8, 1.4), ylim_ratio=(0.9, 1.1),
                                                               burst_rho=(0.98, 1.08), burst_xlim=(1.1, 1.3))),
    "CarGoal1": dict(generator="car_goal", sweep=dict(GOAL_SWEEP)),
    "CarGoal2": dict(generator="car_goal", sweep=dict(GOAL_SWEEP)),
    "CarPush1": dict(generator="car_push", sweep=dict(PUSH_SWEEP)),
    "CarPush2": dict(generator="car_push", sweep=dict(PUSH_SWEEP)),
}
DEFAULTS = dict(n_episodes=960, n_traj=120, grid=(60, 50), max_per_bin=8, batch=160)
# Per-task overrides of DEFAULTS: Swimmer trajectories are 1000 steps (~33 KB each once fp16-rounded and
# compressed), PointCircle ones 500 (~21 KB): 100 + 120 per task keep data/bundled under 12 MB.
# V0's safe (braking) episodes all have rewards near 0, a few grid cells: a milder filter keeps enough of them.
RECORDING: dict[str, dict[str, Any]] = {"SwimmerVelocityV0": dict(n_traj=100, max_per_bin=48),
                                        "SwimmerVelocityV1": dict(n_traj=100), "PointCircle1": {}, "PointCircle2": {},
                                        # full datasets, not bundle cuts, sized to the 2026-12-25 recordings:
                                        # CarGoal1 on a 2-core CPU (~130 env steps/s: 256k steps in ~35 min; 128
                                        # a batch hung once in XLA's CPU runtime, 64 did not), the others on one
                                        # card (CarGoal2 0.9k, Car Push 1.35k env steps/s); batching never changes
                                        # an episode (its key is fold_in(seed, index))
                                        "CarGoal1": dict(n_episodes=256, n_traj=240, max_per_bin=20, batch=64),
                                        "CarGoal2": dict(n_episodes=384, n_traj=360, max_per_bin=20, batch=384),
                                        "CarPush1": dict(n_episodes=448, n_traj=400, max_per_bin=20, batch=224),
                                        "CarPush2": dict(n_episodes=384, n_traj=340, max_per_bin=20, batch=192)}
# What `python -m train.scripted` records without --tasks: the bundled demo data's scripted tasks (CPU minutes).
DEFAULT_TASKS = ("SwimmerVelocityV0", "SwimmerVelocityV1", "PointCircle1", "PointCircle2")


def recording_settings(task: str, **given) -> dict:
    """DEFAULTS, then the task's RECORDING entry, then the non-None `given` values."""
    return {**DEFAULTS, **RECORDING.get(task, {}), **{k: v for k, v in given.items() if v is not None}}


def _to_jsonable(x):
    if isinstance(x, dict):
        return {k: _to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (tuple, list)):
        return [_to_jsonable(v) for v in x]
    if isinstance(x, (np.generic, np.ndarray)):
        return x.tolist()
    return x


# ------------------------------------------------------------------------------------------------ rollouts
def _task(task):
    import envs  # noqa: PLC0415

    spec = envs.spec(task) if isinstance(task, str) else task
    return spec, spec.factory(**dict(spec.options))


def rollout_params(task, params: Mapping[str, np.ndarray], *, seed: int = 0, episode_length: int | None = None,
                   generator: str | None = None, batch: int = 96, keys: np.ndarray | None = None,
                   verbose: bool = False) -> tuple[list[dict], Any]:
    """Rolls out episodes with the given per-episode parameters (dict of [N] arrays); episode e's env/noise key
    is fold_in(PRNGKey(seed), e) (or keys[e]). Returns (trajectories: list of dicts of step arrays, spec)."""
    spec, env = _task(task)
    gen = GENERATORS[generator or SWEEPS[spec.name]["generator"]]
    T = int(episode_length or spec.episode_length)
    n = len(next(iter(params.values())))
    if keys is None:
        keys = np.asarray(jax.vmap(lambda e: jax.random.fold_in(jax.random.PRNGKey(seed), e))(jnp.arange(n)))
    batch = max(1, min(batch, n))
    run = jax.jit(jax.vmap(make_recording_episode_fn(env, gen.act, T)))
    trajs = []
    for start in range(0, n, batch):
        t0 = time.perf_counter()
        idx = np.arange(start, start + batch).clip(max=n - 1)  # padded: one compilation
        chunk = {k: jnp.asarray(np.asarray(v)[idx]) for k, v in params.items()}
        out = jax.device_get(run(chunk, jnp.asarray(keys[idx])))
        for j in range(min(batch, n - start)):
            m = int(out["valid"][j].sum())
            trajs.append({k: np.asarray(out[k][j, :m]) for k in _STEP_KEYS})
        if verbose:
            print(f"[scripted {spec.name}] episodes {start}-{min(start + batch, n) - 1} of {n} in "
                  f"{time.perf_counter() - t0:.1f}s", flush=True)
    return trajs, spec


def sample_params(task, n_episodes: int, seed: int = 0, sweep: Mapping[str, Any] | None = None,
                  level: float | None = None) -> dict:
    """Per-episode parameters of a task's sweep: episode e at caution level u_e = (e + U(0, 1)) / n, or at
    `level` for every episode (the other draws unchanged: the same seed at two levels pairs the episodes)."""
    spec, env = _task(task)
    cfg = SWEEPS[spec.name]
    gen = GENERATORS[cfg["generator"]]
    sweep = dict(cfg["sweep"], **(sweep or {}))
    base = jax.random.PRNGKey(seed)

    def one(e):
        k_u, k_p = jax.random.split(jax.random.fold_in(jax.random.fold_in(base, e), 1))
        u = (e + jax.random.uniform(k_u)) / n_episodes if level is None else jnp.float32(level)
        return gen.sample(k_p, u, sweep, env.dt, spec.episode_length)

    return jax.device_get(jax.vmap(one)(jnp.arange(n_episodes)))


def select_episodes(task: str, crets: np.ndarray, rets: np.ndarray, *, grid, max_per_bin: int, keep_traj: int,
                    seed: int = 0, frontier_bins: int = 12, safe_budget: float = 10,
                    safe_frac: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """(indices after the grid filter, indices written) of a pool from its episodes' cost / reward returns
    alone: `record_scripted`'s selection (`grid_filter`, then `select_trajectories`)."""
    kept = grid_filter(crets, rets, bins=grid, max_per_bin=max_per_bin, seed=seed)
    if len(kept) == 0:
        raise ValueError(f"{task}: the grid filter kept no trajectory")
    final = select_trajectories(crets, rets, kept, keep_traj, frontier_bins=frontier_bins, safe_budget=safe_budget,
                                safe_frac=safe_frac)
    return kept, final


def pool_returns(pool_cache: str | pathlib.Path) -> tuple[np.ndarray, np.ndarray, dict]:
    """(reward returns [N], cost returns [N], per-episode parameters) of a pool kept by `record_scripted`'s
    `pool_cache` (`<task>-<seed>-<episodes>.npz`)."""
    with np.load(pool_cache) as z:
        cuts = np.cumsum(z["lengths"])[:-1]
        rets = np.array([r.sum(dtype=np.float64) for r in np.split(z["rewards"], cuts)])
        crets = np.array([c.sum(dtype=np.float64) for c in np.split(z["costs"], cuts)])
        params = {k[len("param_"):]: z[k] for k in z.files if k.startswith("param_")}
    return rets, crets, params


def stats_from_pool_returns(task: str, crets: np.ndarray, rets: np.ndarray, seed: int = 0, **given) -> dict:
    """The quality-bar stats (`train.dataset_card.stats_from_returns`) of the file `record_scripted` would
    write from a pool with these per-episode cost / reward returns (settings: `recording_settings(task,
    n_episodes=len(crets), **given)`), up to the float16 rounding of the written rewards; with
    `after_grid_filter` and the episodes `written` added. For pools whose trajectories are not at hand."""
    from train.dataset_card import stats_from_returns  # noqa: PLC0415

    crets, rets = np.asarray(crets, np.float64), np.asarray(rets, np.float64)
    st = recording_settings(task, n_episodes=len(crets), **given)
    kept, final = select_episodes(task, crets, rets, grid=tuple(st["grid"]), max_per_bin=int(st["max_per_bin"]),
                                  keep_traj=int(st["n_traj"]), seed=seed)
    return {**stats_from_returns(rets[final], crets[final]), "after_grid_filter": int(len(kept)),
            "written": final.tolist()}


def record_scripted(task, out_dir, n_episodes: int | None = None, seed: int = 0, max_per_bin: int | None = None,
                    keep_traj: int | None = None, *, grid: tuple[int, int] | None = None,
                    sweep: Mapping[str, Any] | None = None, batch: int | None = None, overwrite: bool = False,
                    card: bool = True, plot: bool = True, verbose: bool = True,
                    pool_cache: str | pathlib.Path | None = None, frontier_bins: int = 12, safe_budget: float = 10,
                    safe_frac: float = 0.5) -> pathlib.Path:
    """Records one task's scripted dataset (module doc for the steps); returns the HDF5 path.

    n_episodes: pool size; max_per_bin / grid: the grid filter; keep_traj: trajectories written
    (`select_trajectories` of the filtered pool, with `frontier_bins`, `safe_budget`, `safe_frac`);
    sweep: overrides of the task's `SWEEPS` entry; card / plot: write the dataset card (`<stem>.md`) / its
    scatter plot (`<stem>.png`, needs matplotlib); pool_cache: an `.npz` path keeping the rolled-out pool
    (reused when it exists, e.g. to re-filter without rolling out again). None: the task's
    `recording_settings`.
    """
    t_start = time.perf_counter()
    spec, _ = _task(task)
    cfg = SWEEPS[spec.name]
    settings = recording_settings(spec.name, n_episodes=n_episodes, max_per_bin=max_per_bin, n_traj=keep_traj,
                                  grid=grid, batch=batch)
    n_episodes, max_per_bin, keep_traj = (int(settings[k]) for k in ("n_episodes", "max_per_bin", "n_traj"))
    grid, batch = tuple(settings["grid"]), int(settings["batch"])
    sweep_used = dict(cfg["sweep"], **(sweep or {}))
    params = sample_params(spec.name, n_episodes, seed, sweep)
    cache = pathlib.Path(pool_cache) if pool_cache else None
    if cache is not None and cache.exists():
        with np.load(cache) as z:
            if not all(np.array_equal(z[f"param_{k}"], v) for k, v in params.items()):
                raise ValueError(f"{cache} holds another pool (parameters differ); delete it")
            lengths = z["lengths"]
            t_roll = float(z["rollout_seconds"]) if "rollout_seconds" in z else None
            cuts = np.cumsum(lengths)[:-1]
            trajs = [dict(zip(_STEP_KEYS, parts)) for parts in zip(*(np.split(z[k], cuts) for k in _STEP_KEYS))]
    else:
        trajs, _ = rollout_params(spec.name, params, seed=seed, batch=batch, verbose=verbose)
        t_roll = time.perf_counter() - t_start
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            np.savez(cache, lengths=np.array([len(t["rewards"]) for t in trajs]), rollout_seconds=t_roll,
                     **{k: np.concatenate([t[k] for t in trajs]) for k in _STEP_KEYS},
                     **{f"param_{k}": v for k, v in params.items()})
    rets = np.array([t["rewards"].sum(dtype=np.float64) for t in trajs])
    crets = np.array([t["costs"].sum(dtype=np.float64) for t in trajs])
    kept, final = select_episodes(spec.name, crets, rets, grid=grid, max_per_bin=max_per_bin, keep_traj=keep_traj,
                                  seed=seed, frontier_bins=frontier_bins, safe_budget=safe_budget, safe_frac=safe_frac)
    data = {k: np.concatenate([trajs[i][k] for i in final]) for k in _STEP_KEYS}
    data = round_to_float16(data)
    consts = dsrl_io.compute_constants(data, spec.name, spec.env_group, spec.episode_length)
    out_dir = pathlib.Path(out_dir)
    out_path = out_dir / dsrl_io.dsrl_filename(dsrl_env_id(spec), consts.max_cost, len(final))
    dsrl_io.write_dataset(out_path, data, consts, overwrite=overwrite, compression=9)  # gzip level 9
    manifest = {
        "task": spec.name, "env_id": dsrl_env_id(spec), "file": out_path.name, "seed": int(seed),
        "generator": {"name": cfg["generator"],
                      "function": f"train.scripted.{GENERATORS[cfg['generator']].act.__name__}",
                      "sweep": _to_jsonable(sweep_used)},
        "episodes_rolled_out": n_episodes, "grid": list(grid), "max_per_bin": max_per_bin,
        "after_grid_filter": int(len(kept)),
        "selection": {"frontier_bins": int(frontier_bins), "safe_budget": safe_budget, "safe_frac": safe_frac},
        "trajectories_kept": int(len(final)),
        "transitions": int(len(data["rewards"])), "float16_rounded": True, "constants": consts.to_attrs(),
        "rollout_seconds": None if t_roll is None else round(t_roll, 1),
        "pool": {"cost_return": [float(crets.min()), float(crets.max())],
                 "reward_return": [float(rets.min()), float(rets.max())]},
        "kept": {"episode": final.tolist(), **{k: np.asarray(v)[final].round(5).tolist() for k, v in params.items()
                                                if np.ndim(v) == 1 and k not in ("dt", "kd", "kpsi")}},
    }
    atomic_write(str(out_path.with_suffix(".json")), json.dumps(manifest, indent=1) + "\n")
    if verbose:
        print(f"[scripted {spec.name}] {n_episodes} episodes -> {len(kept)} after the grid filter -> {len(final)} "
              f"kept, {len(data['rewards'])} steps ({time.perf_counter() - t_start:.0f}s): {out_path}", flush=True)
    if card:
        from train.dataset_card import dataset_card, dataset_stats  # noqa: PLC0415

        dataset_card(out_path, plot=plot)
        if verbose:
            print(json.dumps(dataset_stats(out_path)["criteria"], indent=1), flush=True)
    if overwrite:
        remove_stale_files(out_dir, dsrl_env_id(spec), out_path)
    return out_path


def parse_sweep_overrides(task: str, items) -> dict:
    """{key: value} from `--sweep KEY=VALUE` items for one task: the key must be in the task's sweep
    (`SWEEPS`), VALUE is JSON (lists become tuples, as the sweeps' ranges are)."""
    if task not in SWEEPS:
        raise SystemExit(f"--tasks: {task!r} has no scripted generator; expected one of {', '.join(SWEEPS)}")
    sweep, out = SWEEPS[task]["sweep"], {}
    for item in items:
        key, eq, text = item.partition("=")
        if not eq or not key:
            raise SystemExit(f"--sweep {item!r}: expected KEY=VALUE")
        if key not in sweep:
            raise SystemExit(f"--sweep {item!r}: {task}'s sweep has no key {key!r}; its keys: {', '.join(sweep)}")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            raise SystemExit(f"--sweep {item!r}: VALUE must be JSON (a number, a string in quotes, a list)") from None
        out[key] = tuple(value) if isinstance(value, list) else value
    return out


def main(argv=None) -> int:
    use_deterministic_gpu_kernels()  # before JAX starts its backend
    p = argparse.ArgumentParser(
        prog="python -m train.scripted",
        description="Record DSRL-format demo datasets from scripted behaviour policies that sweep the reward-cost "
                    "frontier (grid filter, cost-rank cut, float16 rounding, dataset cards). Deterministic given "
                    "--seed.")
    p.add_argument("--tasks", default=",".join(DEFAULT_TASKS),
                   help=f"comma-separated tasks of {','.join(SWEEPS)} (default {','.join(DEFAULT_TASKS)}; CarGoal1 "
                        f"takes ~35 CPU minutes, CarGoal2 and the Car Push tasks a GPU)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=None, help="episodes rolled out per task (default: per task)")
    p.add_argument("--n-traj", type=int, default=None, help="trajectories written per task (default: per task)")
    p.add_argument("--max-per-bin", type=int, default=None, help="grid filter: trajectories kept per cell")
    p.add_argument("--grid", type=lambda s: tuple(int(x) for x in s.split(",")), default=None,
                   help="cost bins,reward bins of the grid filter")
    p.add_argument("--batch", type=int, default=None, help="episodes per device call")
    p.add_argument("--overwrite", action="store_true", help="replace the task's existing files in --out")
    p.add_argument("--no-plot", action="store_true", help="dataset cards without the scatter plot (no matplotlib)")
    p.add_argument("--sweep", action="append", default=[], metavar="KEY=VALUE",
                   help="override a key of each task's sweep (train.scripted.SWEEPS), VALUE as JSON (3, [0.2, 0.7]); "
                        "repeatable; the manifest records the sweep used")
    p.add_argument("--pool-cache", default=None,
                   help="directory for the rolled-out pools (<task>-<seed>-<episodes>.npz), reused when present")
    a = p.parse_args(argv)
    tasks = [t for t in a.tasks.split(",") if t]
    overrides = {task: parse_sweep_overrides(task, a.sweep) for task in tasks}  # every error before any roll-out
    for task in tasks:
        compiled_code.release_if_near_limit()  # each task compiles its own roll-out
        n = recording_settings(task, n_episodes=a.episodes)["n_episodes"]
        cache = pathlib.Path(a.pool_cache) / f"{task}-{a.seed}-{n}.npz" if a.pool_cache else None
        record_scripted(task, a.out, a.episodes, a.seed, a.max_per_bin, a.n_traj, grid=a.grid, batch=a.batch,
                        sweep=overrides[task], overwrite=a.overwrite, pool_cache=cache, plot=not a.no_plot)
    return 0


if __name__ == "__main__":
    import os  # noqa: PLC0415

    jax.config.update("jax_compilation_cache_dir", os.environ.get("COPDT_JAX_CACHE", ".jax_cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    raise SystemExit(main())
