"""MJX rebuilds of the Safety-Gymnasium tasks of the OSRL benchmark; stands alone (no CoPDT imports).

    import envs
    env = envs.make("SafetyHopperVelocity-v1")      # or "OfflineHopperVelocityGymnasium-v1", "HopperVelocityV1"
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    state = jax.jit(env.step)(state, action)          # state.info["cost"] is 0.0 or 1.0
"""

from envs.base import DsrlConstants, MjxEnv, TaskSpec
from envs.registry import make, names, register, resolve, spec

__all__ = ["DsrlConstants", "MjxEnv", "TaskSpec", "make", "names", "register", "resolve", "spec"]
