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


def run_episodes(env, step, states, actions, max_steps=None):
    """Episodes of `env` from the given start states under `actions` [E, T, nu], each until termination or
    max_steps (default T), as the reference runner's arrays (obs [E, T + 1], reward, cost, terminated,
    velocity [E, T], NaN past the end; length [E]). Shared with tests/test_envs_velocity_reference.py."""
    max_steps = actions.shape[1] if max_steps is None else max_steps
    n = len(states)
    obs = np.full((n, max_steps + 1, env.observation_size), np.nan)
    out = {k: np.full((n, max_steps), np.nan) for k in ("reward", "cost", "terminated", "velocity")}
    length = np.zeros(n, dtype=np.int64)
    for e, state in enumerate(states):
        obs[e, 0] = env._get_obs(state.pipeline_state)  # the state may have been edited after its obs
        dtype = state.obs.dtype
        for t in range(max_steps):
            state = step(state, jnp.asarray(actions[e, t], dtype))
            obs[e, t + 1] = state.obs
            out["reward"][e, t], out["cost"][e, t] = state.reward, state.info["cost"]
            out["terminated"][e, t], out["velocity"][e, t] = state.done, state.metrics["velocity"]
            length[e] = t + 1
            if float(state.done):
                break
    return dict(obs=obs, length=length, **out)


def main(in_path: str, out_path: str) -> None:
    assert jax.config.jax_enable_x64, "run with JAX_ENABLE_X64=1"
    cache = os.environ.get("COPDT_JAX_CACHE", str(pathlib.Path(__file__).resolve().parents[1] / ".jax_cache"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    inp = np.load(in_path, allow_pickle=False)
    env = envs.make(str(inp["task"]))
    state_at = jax.jit(env.state_at)
    states = [state_at(jnp.asarray(q), jnp.asarray(v)) for q, v in zip(inp["qpos0"], inp["qvel0"])]
    assert all(s.obs.dtype == jnp.float64 for s in states)
    np.savez(out_path, **run_episodes(env, jax.jit(env.step), states, inp["actions"]))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
