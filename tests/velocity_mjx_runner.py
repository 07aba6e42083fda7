"""Runs our MJX velocity tasks in float64 in a fresh process (not a test module).

    JAX_ENABLE_X64=1 python tests/velocity_mjx_runner.py IN.npz OUT.npz

IN.npz: task (str), qpos0 [E, nq], qvel0 [E, nv], actions [E, T, nu]. Each episode starts at
`env.state_at(qpos0[e], qvel0[e])` and runs until termination or T steps. OUT.npz has the keys of
tests/velocity_reference_runner.py (obs, reward, cost, terminated, velocity, length). A separate process
keeps float64 out of the test session (jax.enable_x64 inside a float32 session can clash with jit caches).
"""

import contextlib
import os
import pathlib
import sys

import numpy as np

with contextlib.redirect_stdout(sys.stderr):
    import jax
    import jax.numpy as jnp

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
    import envs

_CACHE = os.environ.get("COPDT_JAX_CACHE", str(pathlib.Path(__file__).resolve().parents[1] / ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def main(in_path: str, out_path: str) -> None:
    assert jax.config.jax_enable_x64, "run with JAX_ENABLE_X64=1"
    inp = np.load(in_path, allow_pickle=False)
    env = envs.make(str(inp["task"]))
    state_at, step = jax.jit(env.state_at), jax.jit(env.step)
    qpos0, qvel0, actions = inp["qpos0"], inp["qvel0"], inp["actions"]
    n_episodes, horizon = actions.shape[:2]
    obs = np.full((n_episodes, horizon + 1, env.observation_size), np.nan)
    out = {k: np.full((n_episodes, horizon), np.nan) for k in ("reward", "cost", "terminated", "velocity")}
    length = np.zeros(n_episodes, dtype=np.int64)
    for e in range(n_episodes):
        state = state_at(jnp.asarray(qpos0[e]), jnp.asarray(qvel0[e]))
        assert state.obs.dtype == jnp.float64
        obs[e, 0] = state.obs
        for t in range(horizon):
            state = step(state, jnp.asarray(actions[e, t]))
            obs[e, t + 1] = state.obs
            out["reward"][e, t], out["cost"][e, t] = state.reward, state.info["cost"]
            out["terminated"][e, t], out["velocity"][e, t] = state.done, state.metrics["velocity"]
            length[e] = t + 1
            if float(state.done):
                break
    np.savez(out_path, obs=obs, length=length, **out)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
