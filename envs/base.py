"""Shared pieces of the MJX safety tasks: task metadata and the MJX environment base class.

Every task is an unbatched, pure Brax environment (`brax.envs.base.Env`): `reset(rng) -> State` and
`step(state, action) -> State` can be jitted and vmapped, and Brax's training wrappers (VmapWrapper,
EpisodeWrapper, AutoResetWrapper) apply unchanged. The per-step safety cost is `state.info["cost"]`
(0.0 or 1.0), as DSRL's `info["cost"]`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import Env, State
from mujoco import mjx


@dataclasses.dataclass(frozen=True)
class DsrlConstants:
    """DSRL's per-task normalisation constants (`osrl-dsrl.md`): Rmax, Rmin, max episode cost, trajectories."""

    rmax: float
    rmin: float
    max_cost: float
    num_trajectories: int


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """Static metadata of one registered task.

    Attributes:
      name: canonical (paper) name, e.g. "AntVelocityV1".
      env_group: the CoPDT *environment* (tasks sharing S, A, P), e.g. "AntVelocity".
      observation_size / action_size: flat sizes.
      episode_length: time limit in env steps.
      safety_gym_id / dsrl_id: the ids our users know (dsrl_id is None where DSRL has no data).
      dsrl: DSRL's normalisation constants, or None.
      factory: callable(**options) -> Env.
      options: default keyword options passed to `factory` (overridable in `envs.make`).
    """

    name: str
    env_group: str
    observation_size: int
    action_size: int
    episode_length: int
    safety_gym_id: str
    dsrl_id: str | None
    dsrl: DsrlConstants | None
    factory: Callable[..., Env]
    options: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def aliases(self) -> tuple[str, ...]:
        return tuple(n for n in (self.name, self.safety_gym_id, self.dsrl_id) if n)


# Accepted values of the `matmul_precision` option (jax.default_matmul_precision's names; None: JAX's default).
MATMUL_PRECISIONS = (None, "default", "high", "highest", "bfloat16", "tensorfloat32", "float32")

# Default solver options of every task (see `MjxEnv`; docs/tasks.md "Solver settings"): MuJoCo's 100 Newton
# iterations, 8 line-search iterations (MuJoCo's 50; 8 is 6x less line-search work under vmap, and it rarely
# needs more), full-float32 matmuls. The task families put them in their TaskSpec options, so `envs.make`
# accepts them.
SOLVER_OPTIONS = {"solver": "newton", "jacobian": "auto", "solver_iterations": 100, "ls_iterations": 8,
                  "matmul_precision": "highest"}
# Accepted values of the `solver` and `jacobian` options: MuJoCo's constraint solvers that MJX implements and
# its constraint-Jacobian / mass-matrix layouts (None: the model's own).
SOLVERS = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}
JACOBIANS = {"auto": mujoco.mjtJacobian.mjJAC_AUTO, "dense": mujoco.mjtJacobian.mjJAC_DENSE,
             "sparse": mujoco.mjtJacobian.mjJAC_SPARSE}
# The solver settings that take no batched Cholesky factorisation (docs/tasks.md "A CPU pitfall"): CG needs none in
# its iterations, and MJX factors a sparse mass matrix with its own LDL instead of `cho_factor`.
CPU_SAFE_SOLVER = {"solver": "cg", "jacobian": "sparse"}


def with_physics_precision(method):
    """Decorator for an env's public methods (`reset`, `step`, ...): traces them under
    `jax.default_matmul_precision(self.matmul_precision)` (see `MjxEnv`)."""

    @functools.wraps(method)
    def wrapped(self, *args, **kwargs):
        scope = (contextlib.nullcontext() if self.matmul_precision is None
                 else jax.default_matmul_precision(self.matmul_precision))
        with scope:
            return method(self, *args, **kwargs)

    return wrapped


def _positive_int_or_none(name: str, value) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer or None, got {value!r}")
    return value


class MjxEnv(Env):
    """Base class of the MJX tasks: holds the (static) MuJoCo/MJX models and steps physics in `lax.scan`.

    Subclasses build an `mujoco.MjModel` and call `super().__init__(mj_model, n_substeps, ...)`, then
    implement `reset` and `step` (decorated with `with_physics_precision`). The object holds static data only;
    all episode state lives in `State`.

    Solver and precision options (every task takes them through `envs.make`):
      solver: "newton" (MuJoCo's default, and Safety-Gymnasium's) or "cg" (conjugate gradient: no Hessian
        factorisation in its iterations); None: the model's own.
      jacobian: "auto" (MuJoCo's default: dense below 60 dofs), "dense" or "sparse"; None: the model's own.
        MJX factors a dense mass matrix with `jax.scipy.linalg.cho_factor` and a sparse one with its own LDL.
        `CPU_SAFE_SOLVER` (solver "cg", jacobian "sparse") calls no Cholesky at all: the batched-CPU way round
        docs/tasks.md "A CPU pitfall". Both solvers minimise the same convex problem, so they agree to the solver
        tolerance (tests/test_envs_navigation.py), not bit for bit.
      solver_iterations / ls_iterations: MuJoCo's `opt.iterations` / `opt.ls_iterations` (None: the model's
        own). MJX runs the line search as a fixed-length scan of conditionals; under
        vmap on an accelerator the conditionals become selects, so every one of the ls_iterations is computed
        for every solver iteration, where C MuJoCo and an unbatched MJX step stop early.
      matmul_precision: JAX's default matmul precision while the task is traced ("highest" by default: full
        float32 products). On Ampere and newer GPUs JAX's own default lets float32 matmuls run as TF32
        (10-bit mantissa), too coarse for the constraint solver's tolerance and for agreement with C MuJoCo;
        on CPU the two are the same. None leaves JAX's setting alone.
    """

    def __init__(self, mj_model: mujoco.MjModel, n_substeps: int, *,
                 solver: str | None = SOLVER_OPTIONS["solver"],
                 jacobian: str | None = SOLVER_OPTIONS["jacobian"],
                 solver_iterations: int | None = SOLVER_OPTIONS["solver_iterations"],
                 ls_iterations: int | None = SOLVER_OPTIONS["ls_iterations"],
                 matmul_precision: str | None = SOLVER_OPTIONS["matmul_precision"]):
        solver_iterations = _positive_int_or_none("solver_iterations", solver_iterations)
        ls_iterations = _positive_int_or_none("ls_iterations", ls_iterations)
        if matmul_precision not in MATMUL_PRECISIONS:
            raise ValueError(f"matmul_precision must be one of {MATMUL_PRECISIONS}, got {matmul_precision!r}")
        for name, value, table in (("solver", solver, SOLVERS), ("jacobian", jacobian, JACOBIANS)):
            if value is not None and value not in table:
                raise ValueError(f"{name} must be one of {sorted(table)} or None, got {value!r}")
            if value is not None:
                setattr(mj_model.opt, name, table[value])  # opt.solver / opt.jacobian
        if solver_iterations is not None:
            mj_model.opt.iterations = solver_iterations
        if ls_iterations is not None:
            mj_model.opt.ls_iterations = ls_iterations
        self.mj_model = mj_model
        self.mjx_model = mjx.put_model(mj_model)
        self.n_substeps = int(n_substeps)
        self.matmul_precision = matmul_precision

    @property
    def dt(self) -> float:
        """Duration of one env step in seconds (timestep x frame skip)."""
        return float(self.mj_model.opt.timestep) * self.n_substeps

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def action_size(self) -> int:
        return int(self.mj_model.nu)

    @property
    def observation_size(self) -> int:
        rng = jax.random.PRNGKey(0)
        return int(jax.eval_shape(self.reset, rng).obs.shape[-1])

    def make_data(self, qpos: jax.Array, qvel: jax.Array) -> mjx.Data:
        """MJX data at (qpos, qvel), with derived quantities (positions, sensors) computed."""
        data = mjx.make_data(self.mjx_model)
        data = data.replace(qpos=qpos, qvel=qvel, ctrl=jnp.zeros(self.mj_model.nu))
        return mjx.forward(self.mjx_model, data)

    def physics_step(
        self,
        data: mjx.Data,
        ctrl: jax.Array,
        before_substep: Callable[[mjx.Data], mjx.Data] | None = None,
    ) -> mjx.Data:
        """Applies `ctrl` and advances `n_substeps` physics steps (optionally editing data before each)."""
        data = data.replace(ctrl=ctrl)

        def substep(d, unused_t):
            if before_substep is not None:
                d = before_substep(d)
            return mjx.step(self.mjx_model, d), None

        data, _ = jax.lax.scan(substep, data, None, length=self.n_substeps)
        return data


__all__ = ["DsrlConstants", "TaskSpec", "MjxEnv", "MATMUL_PRECISIONS", "SOLVER_OPTIONS", "State", "Env",
           "with_physics_precision"]
