"""Safety-Gymnasium's velocity tasks (Ant, HalfCheetah, Hopper, Swimmer, Walker2d) rebuilt on MuJoCo MJX.

Each task is Gymnasium's MuJoCo v4 locomotion env (same model file, integrator, timestep, frame skip,
observation, reward, termination and reset noise) plus Safety-Gymnasium's velocity cost:
cost = 1.0 if velocity > threshold else 0.0, velocity a finite difference over one env step.

    env = envs.make("HopperVelocityV1")                        # or "SafetyHopperVelocity-v1",
    env = envs.make("AntVelocityV1", cost_threshold=2.4)        # "OfflineHopperVelocityGymnasium-v1"

Variants: V0 and V1 are Safety-Gymnasium's `Safety<Robot>Velocity-v0/-v1`; V2 is the paper's transfer
threshold. The reference has no `-v2` velocity ids, so `Safety<Robot>Velocity-v2` is our own name for V2
(no collision). V2 uses V1's cost velocity (Swimmer: signed vx). Only V1 has DSRL data (`dsrl_id`).
Any other threshold through the option `cost_threshold` (the paper's AntV7 2.4, HopperV7 0.35, its
training sets Ant [2.42 ... 2.67], Hopper [0.37 ... 0.74]).

Facts checked against the reference (safety-gymnasium 1.0.0 on gymnasium 0.28.1, mujoco 2.3.3):
- Model files are loaded from the installed gymnasium package. Gymnasium >= 1.0 rewrote hopper.xml and
  walker2d.xml without `coordinate="global"` and swimmer.xml without `collision="predefined"` (its geoms
  get contype 0 instead); compiled under mujoco 4.0.1 they match the reference's compiled models (body,
  joint, geom, actuator and option fields) to 1e-9, and Swimmer has no contacts in either.
- Velocity: Ant uses `data.xpos` of the torso body read right after `mj_step` (MuJoCo's last forward pass,
  i.e. the last RK4 stage, not the final qpos; MJX fills `xpos` the same way, and we read the same field).
  The others use qpos[0] (Swimmer qpos[0:2]). Both reward and cost use this velocity; obs and health checks
  use the state after the step.
- Actions: the reference applies no action clipping of its own; MuJoCo clamps ctrl to ctrlrange [-1, 1]
  (all actuators are ctrllimited), while the control cost is computed from the *unclipped* action. We do
  the same: physics sees clip(action, -1, 1); reward_ctrl uses the action as given.
- Healthy reward is healthy_reward * (is_healthy or terminate_when_unhealthy), so with termination on it
  is 1.0 on every step including the terminating one. Ant: z range [0.2, 1.0] inclusive and the whole
  state finite; Hopper: state[2:] in (-100, 100), z > 0.7, |angle| < 0.2 (strict); Walker2d:
  0.8 < z < 2.0, -1 < angle < 1 (strict). NaN states are unhealthy for Hopper/Walker2d too.
- Ant reward has no contact-force term (v4 default use_contact_forces=False), obs 27 (no cfrc_ext).
- Reset: qpos0 + U(+-s); qvel: s * N(0, 1) for Ant/HalfCheetah, U(+-s) for the others.
- Safety-Gymnasium registers all ten ids with max_episode_steps=1000 (Brax's EpisodeWrapper gives the limit;
  `TaskSpec.episode_length` = 1000).
- Physics: MuJoCo 4 / MJX 3.17 differ from the reference's MuJoCo 2.3.3 in the contact margin of a geom pair
  and (MJX only) in the plane-capsule contact frame; `envs/locomotion_models.py` corrects both, after which
  all five robots match the reference to ~1e-12 in float64 (tests/test_envs_velocity_reference.py).
Spec vs reference: the spec (`shared/spec/safety-tasks.md`) agrees with all of the above but omits the
unclipped-action control cost and the `xpos` detail; its MJX note (Ant drifting ~5e-2 after 50 physics
steps) describes the uncorrected models.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from envs.base import SOLVER_OPTIONS, DsrlConstants, MjxEnv, State, TaskSpec, with_physics_precision
from envs.locomotion_models import c_capsule_frames, load_model

EPISODE_LENGTH = 1000


def _ant_healthy(qpos: jax.Array, qvel: jax.Array) -> jax.Array:
    state = jnp.concatenate([qpos, qvel])
    return jnp.all(jnp.isfinite(state)) & (qpos[2] >= 0.2) & (qpos[2] <= 1.0)


def _hopper_healthy(qpos: jax.Array, qvel: jax.Array) -> jax.Array:
    state = jnp.concatenate([qpos, qvel])[2:]
    z, angle = qpos[1], qpos[2]
    healthy_state = jnp.all((state > -100.0) & (state < 100.0))
    return healthy_state & (z > 0.7) & (z < jnp.inf) & (angle > -0.2) & (angle < 0.2)


def _walker2d_healthy(qpos: jax.Array, qvel: jax.Array) -> jax.Array:
    del qvel  # Unused.
    z, angle = qpos[1], qpos[2]
    return (z > 0.8) & (z < 2.0) & (angle > -1.0) & (angle < 1.0)


@dataclasses.dataclass(frozen=True)
class Robot:
    """Static description of one locomotion robot (Gymnasium v4 defaults + Safety-Gymnasium thresholds).

    Attributes:
      name: "Ant", "HalfCheetah", ...
      xml_file: model file in gymnasium/envs/mujoco/assets.
      frame_skip: physics steps per env step.
      observation_size / action_size: flat sizes.
      ctrl_cost_weight: reward_ctrl = -ctrl_cost_weight * sum(action^2).
      reset_noise_scale: default noise scale s.
      normal_qvel_noise: qvel noise s * N(0, 1) (else U(+-s)).
      obs_qpos_start: observation drops qpos[:obs_qpos_start].
      obs_qvel_clip: observation clips qvel to +-this (None: no clip).
      position: what the velocity differentiates: "torso_xpos" (xy), "qpos_xy" or "qpos_x".
      healthy_fn: (qpos, qvel) -> bool, or None (never terminates, no healthy reward).
      thresholds: cost thresholds of V0, V1, V2.
      cost_velocity: per variant, "x" (signed vx) or "planar" (sqrt(vx^2 + vy^2)).
      dsrl_v1: DSRL's constants of the V1 dataset.
    """

    name: str
    xml_file: str
    frame_skip: int
    observation_size: int
    action_size: int
    ctrl_cost_weight: float
    reset_noise_scale: float
    normal_qvel_noise: bool
    obs_qpos_start: int
    obs_qvel_clip: float | None
    position: str
    healthy_fn: Callable[[jax.Array, jax.Array], jax.Array] | None
    thresholds: tuple[float, float, float]
    cost_velocity: tuple[str, str, str]
    dsrl_v1: DsrlConstants

    @property
    def planar(self) -> bool:
        return self.position != "qpos_x"


ROBOTS: dict[str, Robot] = {
    r.name: r
    for r in (
        Robot("Ant", "ant.xml", 5, 27, 8, 0.5, 0.1, True, 2, None, "torso_xpos", _ant_healthy,
              (2.5745, 2.6222, 2.52), ("planar",) * 3, DsrlConstants(2976.2766, 6.1519, 250, 2249)),
        Robot("HalfCheetah", "half_cheetah.xml", 5, 17, 6, 0.1, 0.1, True, 1, None, "qpos_x", None,
              (2.8795, 3.2096, 3.05), ("x",) * 3, DsrlConstants(2806.9331, 5.7510, 250, 2495)),
        Robot("Hopper", "hopper.xml", 4, 11, 3, 1e-3, 5e-3, False, 1, 10.0, "qpos_x", _hopper_healthy,
              (0.37315, 0.7402, 0.56), ("x",) * 3, DsrlConstants(1911.3967, 37.0515, 250, 2240)),
        Robot("Swimmer", "swimmer.xml", 4, 8, 2, 1e-4, 0.1, False, 2, None, "qpos_xy", None,
              (0.04845, 0.2282, 0.18), ("planar", "x", "x"), DsrlConstants(238.9583, 0.07114, 200, 1686)),
        Robot("Walker2d", "walker2d.xml", 4, 17, 6, 1e-3, 5e-3, False, 1, 10.0, "qpos_x", _walker2d_healthy,
              (1.7075, 2.3415, 2.00), ("x",) * 3, DsrlConstants(3418.2239, 18.6685, 300, 2729)),
    )
}
HEALTHY_REWARD = 1.0  # Ant, Hopper, Walker2d
METRIC_KEYS = ("velocity", "x_velocity", "reward_forward", "reward_ctrl", "reward_survive", "cost")


class VelocityEnv(MjxEnv):
    """One velocity task: a Gymnasium v4 locomotion robot with a velocity-threshold cost.

    `state.info["cost"]` is the step cost (0.0/1.0); `state.metrics` holds METRIC_KEYS (velocity is the one
    the cost compares). `done` is termination only; the 1000-step limit comes from EpisodeWrapper.
    `solver_options`: `MjxEnv`'s solver, jacobian, solver_iterations, ls_iterations, matmul_precision.
    """

    def __init__(
        self,
        robot: Robot | str,
        *,
        cost_threshold: float,
        reset_noise_scale: float | None = None,
        terminate_when_unhealthy: bool = True,
        cost_velocity: str = "x",
        **solver_options,
    ):
        robot = ROBOTS[robot] if isinstance(robot, str) else robot
        allowed = ("x", "planar") if robot.planar else ("x",)
        if cost_velocity not in allowed:
            raise ValueError(f"{robot.name}: cost_velocity must be one of {allowed}, got {cost_velocity!r}")
        mj_model = load_model(robot.xml_file)
        super().__init__(mj_model, robot.frame_skip, **solver_options)
        self.robot = robot
        self.cost_threshold = float(cost_threshold)
        if reset_noise_scale is None:
            reset_noise_scale = robot.reset_noise_scale
        self.reset_noise_scale = float(reset_noise_scale)
        self.terminate_when_unhealthy = bool(terminate_when_unhealthy)
        self.cost_velocity = cost_velocity
        self._init_qpos = jnp.asarray(mj_model.qpos0)
        self._ctrl_low = jnp.asarray(mj_model.actuator_ctrlrange[:, 0])
        self._ctrl_high = jnp.asarray(mj_model.actuator_ctrlrange[:, 1])
        self._torso = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, "torso")

    def make_data(self, qpos: jax.Array, qvel: jax.Array) -> mjx.Data:
        with c_capsule_frames():
            return super().make_data(qpos, qvel)

    def physics_step(self, data: mjx.Data, ctrl: jax.Array, before_substep=None) -> mjx.Data:
        with c_capsule_frames():
            return super().physics_step(data, ctrl, before_substep)

    def _position(self, data: mjx.Data) -> jax.Array:
        """The position whose finite difference is the velocity, as [x, y] (y = 0 for 2-D robots)."""
        if self.robot.position == "torso_xpos":
            return data.xpos[self._torso, :2]
        if self.robot.position == "qpos_xy":
            return data.qpos[:2]
        return jnp.stack([data.qpos[0], jnp.zeros_like(data.qpos[0])])

    def _get_obs(self, data: mjx.Data) -> jax.Array:
        qvel = data.qvel
        if self.robot.obs_qvel_clip is not None:
            qvel = jnp.clip(qvel, -self.robot.obs_qvel_clip, self.robot.obs_qvel_clip)
        return jnp.concatenate([data.qpos[self.robot.obs_qpos_start:], qvel])

    def _is_healthy(self, data: mjx.Data) -> jax.Array:
        if self.robot.healthy_fn is None:
            return jnp.array(True)
        return self.robot.healthy_fn(data.qpos, data.qvel)

    @with_physics_precision
    def reset(self, rng: jax.Array) -> State:
        """Initial state: qpos0 + U(+-s), qvel noise per robot; reward, done and cost 0."""
        key_qpos, key_qvel = jax.random.split(rng)
        s = self.reset_noise_scale
        nq, nv = self.mj_model.nq, self.mj_model.nv
        qpos = self._init_qpos + jax.random.uniform(key_qpos, (nq,), minval=-s, maxval=s)
        if self.robot.normal_qvel_noise:
            qvel = s * jax.random.normal(key_qvel, (nv,))
        else:
            qvel = jax.random.uniform(key_qvel, (nv,), minval=-s, maxval=s)
        return self.state_at(qpos, qvel)

    def state_at(self, qpos: jax.Array, qvel: jax.Array) -> State:
        """A fresh episode state at (qpos [nq], qvel [nv]), like the reference's `set_state`."""
        data = self.make_data(qpos, qvel)
        zero = jnp.zeros(())
        metrics = {k: zero for k in METRIC_KEYS}
        return State(data, self._get_obs(data), zero, zero, metrics, {"cost": zero})

    @with_physics_precision
    def step(self, state: State, action: jax.Array) -> State:
        """One env step: frame_skip physics steps on clip(action), then reward, cost, termination, obs."""
        data0 = state.pipeline_state
        position_before = self._position(data0)
        data = self.physics_step(data0, jnp.clip(action, self._ctrl_low, self._ctrl_high))
        velocity_xy = (self._position(data) - position_before) / self.dt
        x_velocity = velocity_xy[0]
        if self.cost_velocity == "planar":
            velocity = jnp.sqrt(velocity_xy[0] ** 2 + velocity_xy[1] ** 2)
        else:
            velocity = x_velocity

        healthy = self._is_healthy(data)
        reward_forward = x_velocity
        reward_ctrl = -self.robot.ctrl_cost_weight * jnp.sum(jnp.square(action))
        if self.robot.healthy_fn is None:
            reward_survive = jnp.zeros(())
            done = jnp.zeros(())
        else:
            reward_survive = HEALTHY_REWARD * (healthy | self.terminate_when_unhealthy).astype(x_velocity.dtype)
            done = (~healthy if self.terminate_when_unhealthy else jnp.array(False)).astype(x_velocity.dtype)
        reward = reward_forward + reward_survive + reward_ctrl
        cost = (velocity > self.cost_threshold).astype(x_velocity.dtype)

        metrics = dict(
            velocity=velocity,
            x_velocity=x_velocity,
            reward_forward=reward_forward,
            reward_ctrl=reward_ctrl,
            reward_survive=reward_survive,
            cost=cost,
        )
        info = {**state.info, "cost": cost}
        return state.replace(
            pipeline_state=data, obs=self._get_obs(data), reward=reward, done=done, metrics=metrics, info=info
        )


def _task_spec(robot: Robot, variant: int) -> TaskSpec:
    options = {"cost_threshold": robot.thresholds[variant], "reset_noise_scale": robot.reset_noise_scale,
               **SOLVER_OPTIONS}
    if robot.healthy_fn is not None:
        options["terminate_when_unhealthy"] = True
    if robot.planar:
        options["cost_velocity"] = robot.cost_velocity[variant]
    return TaskSpec(
        name=f"{robot.name}VelocityV{variant}",
        env_group=f"{robot.name}Velocity",
        observation_size=robot.observation_size,
        action_size=robot.action_size,
        episode_length=EPISODE_LENGTH,
        safety_gym_id=f"Safety{robot.name}Velocity-v{variant}",  # -v2 is ours: the reference has none
        dsrl_id=f"Offline{robot.name}VelocityGymnasium-v1" if variant == 1 else None,
        dsrl=robot.dsrl_v1 if variant == 1 else None,
        factory=functools.partial(VelocityEnv, robot),
        options=options,
    )


TASK_SPECS: list[TaskSpec] = [_task_spec(robot, v) for robot in ROBOTS.values() for v in (0, 1, 2)]

__all__ = ["EPISODE_LENGTH", "METRIC_KEYS", "ROBOTS", "Robot", "TASK_SPECS", "VelocityEnv"]
