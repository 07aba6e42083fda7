"""Runs the reference Safety-Gymnasium velocity tasks on given initial states and actions (not a test module).

Run with the reference interpreter (its own venv, never the project's):
    /tmp/sg-ref/bin/python tests/velocity_reference_runner.py IN.npz OUT.npz
IN.npz: env_id (str), qpos0 [E, nq], qvel0 [E, nv], actions [E, T, nu]; optional cost_threshold (overrides
the task's `_velocity_threshold`). Each episode starts at reset(seed=e) then set_state(qpos0[e], qvel0[e]) and
runs the actions until termination or T steps. OUT.npz: obs [E, T + 1, obs], reward / cost / terminated /
x_velocity / y_velocity [E, T] (NaN after the episode ends; y_velocity 0 for the 2-D robots), length [E].
Only numeric arrays; no pickle.
"""

import sys

import numpy as np
import safety_gymnasium


def main(in_path: str, out_path: str) -> None:
    inp = np.load(in_path, allow_pickle=False)
    env = safety_gymnasium.make(str(inp["env_id"]))
    env.reset(seed=0)
    task = env.unwrapped
    if "cost_threshold" in inp.files:
        task._velocity_threshold = float(inp["cost_threshold"])
    qpos0, qvel0, actions = inp["qpos0"], inp["qvel0"], inp["actions"]
    n_episodes, horizon = actions.shape[:2]
    obs_size = env.observation_space.shape[0]
    obs = np.full((n_episodes, horizon + 1, obs_size), np.nan)
    keys = ("reward", "cost", "terminated", "x_velocity", "y_velocity")
    out = {k: np.full((n_episodes, horizon), np.nan) for k in keys}
    length = np.zeros(n_episodes, dtype=np.int64)
    for e in range(n_episodes):
        env.reset(seed=e)
        task.set_state(qpos0[e], qvel0[e])
        obs[e, 0] = task._get_obs()
        for t in range(horizon):
            o, r, c, terminated, truncated, info = env.step(actions[e, t])
            obs[e, t + 1] = o
            out["reward"][e, t], out["cost"][e, t] = r, c
            out["terminated"][e, t], out["x_velocity"][e, t] = terminated, info["x_velocity"]
            out["y_velocity"][e, t] = info.get("y_velocity", 0.0)
            length[e] = t + 1
            if terminated or truncated:
                break
    np.savez(out_path, obs=obs, length=length, **out)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
