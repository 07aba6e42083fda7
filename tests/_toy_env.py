"""A tiny pure-JAX Brax env with a synthetic 0/1 cost, for the behaviour-agent and recording tests.

Each step draws a fresh target x ~ U(-1, 1) (observed); reward = 1 - (a0 - x)^2 - 0.1 * a1^2;
cost = 1 if a0 > 0.5, as a velocity task's cost with a0 its velocity (`metrics["velocity"]`). With
`terminate_above` set, the episode terminates when the new x exceeds it.
"""

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from envs.base import TaskSpec


class ToyCostEnv(Env):
    def __init__(self, terminate_above: float | None = None):
        self.terminate_above = terminate_above

    @property
    def observation_size(self) -> int:
        return 2

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "toy"

    def _obs(self, x, t):
        return jnp.stack([x, t / 10.0])

    def reset(self, rng):
        key, key_x = jax.random.split(rng)
        x = jax.random.uniform(key_x, (), minval=-1.0, maxval=1.0)
        ps = {"key": key, "x": x, "t": jnp.zeros(())}
        zero = jnp.zeros(())
        return State(ps, self._obs(x, ps["t"]), zero, zero, {"velocity": zero}, {"cost": zero})

    def step(self, state, action):
        ps = state.pipeline_state
        a = jnp.clip(action, -1.0, 1.0)
        reward = 1.0 - (a[0] - ps["x"]) ** 2 - 0.1 * a[1] ** 2
        cost = (a[0] > 0.5).astype(jnp.float32)
        key, key_x = jax.random.split(ps["key"])
        x = jax.random.uniform(key_x, (), minval=-1.0, maxval=1.0)
        t = ps["t"] + 1.0
        done = jnp.zeros(()) if self.terminate_above is None else (x > self.terminate_above).astype(jnp.float32)
        ps = {"key": key, "x": x, "t": t}
        return state.replace(pipeline_state=ps, obs=self._obs(x, t), reward=reward, done=done,
                             metrics={"velocity": a[0]}, info={**state.info, "cost": cost})


def toy_spec(episode_length: int = 16, terminate_above: float | None = None, name: str = "ToyCost") -> TaskSpec:
    return TaskSpec(name=name, env_group="ToyCost", observation_size=2, action_size=2,
                    episode_length=episode_length, safety_gym_id=f"Safety{name}-v0", dsrl_id=None, dsrl=None,
                    factory=ToyCostEnv, options={"terminate_above": terminate_above})


def write_toy_snapshots(directory, spec: TaskSpec, n: int = 3, hidden: int = 8):
    """`n` behaviour snapshots of distinct behaviours (log_std = update index) for `spec`, as train.snapshots
    writes them; returns the directory."""
    from train import networks as nets  # noqa: PLC0415
    from train.snapshots import save_snapshot  # noqa: PLC0415

    networks = nets.make_networks(spec.observation_size, spec.action_size, (hidden,), "tanh")
    for u in range(n):
        params = networks.init(jax.random.PRNGKey(u))
        params["actor"]["log_std"] = params["actor"]["log_std"] * 0 + u
        norm = nets.normaliser_init(spec.observation_size)
        arrays = {"actor": params["actor"], "obs_norm": {"mean": norm.mean, "var": norm.var, "count": norm.count}}
        save_snapshot(directory, jax.device_get(arrays), {
            "task": spec.name, "update": 10 * u, "observation_size": spec.observation_size,
            "action_size": spec.action_size, "hidden_sizes": [hidden], "activation": "tanh", "obs_clip": 10.0,
            "episode_length": spec.episode_length})
    return directory
