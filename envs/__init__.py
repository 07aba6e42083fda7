"""MJX rebuilds of the Safety-Gymnasium tasks of the OSRL benchmark; stands alone (no CoPDT imports).

    import envs
    env = envs.make("SafetyHopperVelocity-v1")      # or "OfflineHopperVelocityGymnasium-v1", "HopperVelocityV1"
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    state = jax.jit(env.step)(state, action)          # state.info["cost"] is 0.0 or 1.0

Velocity tasks (envs/velocity.py): {Ant, HalfCheetah, Hopper, Swimmer, Walker2d}VelocityV{0, 1, 2}, V0/V1 as
Safety-Gymnasium's -v0/-v1, V2 the paper's transfer threshold; any other threshold with
`envs.make("AntVelocityV1", cost_threshold=2.4)`. The 1000-step limit comes from Brax's EpisodeWrapper
(`envs.spec(name).episode_length`). On a CPU, `envs.make(name, **envs.CPU_SAFE_SOLVER)` (conjugate-gradient
solver, sparse mass matrix) keeps batched steps clear of the LAPACK Cholesky deadlock (docs/tasks.md "A CPU pitfall").
"""

import contextlib as _contextlib
import io as _io

# mujoco.mjx prints "Failed to import warp" to STDOUT when its optional Warp backend is absent (always on
# CPU); import it once quietly so that the command line's and the benchmarks' stdout (JSON lines) stay clean.
with _contextlib.redirect_stdout(_io.StringIO()):
    from mujoco import mjx as _mjx  # noqa: F401

from envs.base import CPU_SAFE_SOLVER, DsrlConstants, MjxEnv, TaskSpec  # noqa: E402
from envs.registry import make, names, register, resolve, spec, with_options  # noqa: E402
from envs.wrappers import BudgetWrapper, SequentialBatchWrapper, SpeedTargetWrapper  # noqa: E402

__all__ = ["BudgetWrapper", "CPU_SAFE_SOLVER", "DsrlConstants", "MjxEnv", "SequentialBatchWrapper",
           "SpeedTargetWrapper", "TaskSpec", "make", "names", "register", "resolve", "spec", "with_options"]
