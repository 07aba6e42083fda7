"""Brax-style wrappers of the MJX tasks.

`BudgetWrapper` is Sauté RL's state augmentation (Sootla et al., ICML 2022): each episode draws a safety
budget, the observation gains the budget still left, and `info["budget_left"]` tells a learner when it has
been overspent (Sauté replaces the reward from then on). A policy that sees its remaining budget can spend
it, so one agent trained over a range of budgets traces the reward-cost frontier.

`SpeedTargetWrapper` commands a speed, as the velocity-command (joystick) tasks of legged locomotion do: each
episode draws a target speed, the observation gains it, and `info["speed_excess"]` is how far the step's
velocity (`metrics["velocity"]`, the one a velocity task's cost compares with its threshold) went above it. A
learner that is penalised for the excess learns one gait per target speed, and on a velocity task, whose
cost is one for every step above the threshold, targets around the threshold cost smoothly more as they
rise: the reward-cost frontier of a velocity task, traced by the speed instead of a cost budget.

`SequentialBatchWrapper` makes a task's `reset` and `step` run one batch row after another when they are
vmapped (`jax.custom_batching.sequential_vmap`: a `lax.map` over the rows), while everything around them
(a policy, the episode bookkeeping) stays vmapped. Outside vmap it changes nothing.

Why: on CPU with jaxlib 0.10.x, a vmapped MJX step can deadlock XLA:CPU on machines with few cores. MJX's
Newton solver factors its Hessian with `jax.scipy.linalg.cho_factor`; batched, that is LAPACK `potrf`
through jaxlib's `ParallelBatchMap`, which hands the batch to the intra-op thread pool and blocks the
calling pool thread until it is done. When every pool thread is such a waiter nothing runs. We saw it on a
2-core machine with CarButton2 (every `tf_XLAEigen` worker in `BlockingCounter::Wait` under
`CholeskyFactorization`). Unbatched factorisations run inline, so the wrapped task gives the same numbers and
cannot wedge; it is slower on CPU (no vectorisation across rows), and on a GPU there is no reason to use it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper


class _FeatureWrapper(Wrapper):
    """A task whose observation gains one scalar feature, carried beside the task's pipeline state.

    The carried value rides in `pipeline_state` as `(task_pipeline_state, value)`, so Brax's AutoResetWrapper,
    which restores the first pipeline state and observation of an env, restores it too. Subclasses say what
    the feature is (`_augment`)."""

    @property
    def observation_size(self) -> int:
        return int(self.env.observation_size) + 1

    def task_observation(self, obs: jax.Array) -> jax.Array:
        """The wrapped task's own observation (the feature dropped)."""
        return obs[..., :-1]

    def _with_feature(self, state: State, carried: jax.Array, feature: jax.Array, info: dict) -> State:
        """`state` of the task with `carried` beside its pipeline state, `feature` appended to its observation
        and `info` merged into its info."""
        return state.replace(pipeline_state=(state.pipeline_state, carried),
                             obs=jnp.concatenate([state.obs, feature.astype(state.obs.dtype)[..., None]], -1),
                             info={**state.info, **info})

    def _task_step(self, state: State, action: jax.Array) -> tuple[State, jax.Array]:
        """(the task's next state, the carried value) of a wrapped `state`."""
        ps, carried = state.pipeline_state
        inner = self.env.step(state.replace(pipeline_state=ps, obs=self.task_observation(state.obs)), action)
        return inner, carried


class BudgetWrapper(_FeatureWrapper):
    """Appends the remaining safety budget to the observation (Sauté RL's augmented state).

    `reset(rng)` draws the episode's budget b ~ U(budget_min, budget_max) (from a key folded out of `rng`, so
    the task's own reset is the unwrapped one); `step` subtracts the step's `info["cost"]`. The observation
    is `concat(task_obs, [left / scale])` (scale defaults to budget_max; pass the training's budget_max to run a
    trained policy at one fixed budget, budget_min = budget_max = b); `info["budget_left"]` is what is left
    after the step (negative once overspent) and `info["budget"]` the episode's budget. The budget left rides in
    `pipeline_state` (`_FeatureWrapper`), so an auto-reset refills it. Rewards and costs pass through
    unchanged.
    """

    def __init__(self, env: Env, budget_min: float, budget_max: float, scale: float | None = None):
        if not 0.0 <= budget_min <= budget_max:
            raise ValueError(f"BudgetWrapper needs 0 <= budget_min <= budget_max, got budget_min={budget_min}, "
                             f"budget_max={budget_max}")
        if (budget_max if scale is None else scale) <= 0.0:
            raise ValueError(f"BudgetWrapper: the feature's scale (budget_max unless given) must be > 0, got "
                             f"scale={scale}, budget_max={budget_max}")
        super().__init__(env)
        self.budget_min, self.budget_max = float(budget_min), float(budget_max)
        self.scale = float(budget_max if scale is None else scale)

    def _augment(self, state: State, left: jax.Array, budget: jax.Array) -> State:
        return self._with_feature(state, left, left / self.scale, {"budget_left": left, "budget": budget})

    def reset(self, rng: jax.Array) -> State:
        budget = jax.random.uniform(jax.random.fold_in(rng, 0x5A07E), (), jnp.float32, self.budget_min,
                                    self.budget_max)
        return self.reset_with_budget(rng, budget)

    def reset_with_budget(self, rng: jax.Array, budget: jax.Array) -> State:
        """`reset` with a given (possibly traced) budget instead of a drawn one."""
        budget = jnp.asarray(budget, jnp.float32)
        return self._augment(self.env.reset(rng), budget, budget)

    def step(self, state: State, action: jax.Array) -> State:
        inner, left = self._task_step(state, action)
        return self._augment(inner, left - inner.info["cost"].astype(jnp.float32), state.info["budget"])


class SpeedTargetWrapper(_FeatureWrapper):
    """Appends a commanded target speed to the observation and reports how far the velocity exceeds it.

    `reset(rng)` draws the episode's target v* ~ U(speed_min, speed_max) (from a key folded out of `rng`, so
    the task's own reset is the unwrapped one); the observation is `concat(task_obs, [v* / scale])` (scale
    defaults to speed_max); `info["target_speed"]` is v* and `info["speed_excess"]` is max(0, v - v*) for the
    step's `metrics["velocity"]` v (0 after a reset). The target rides in `pipeline_state` (`_FeatureWrapper`),
    so an env keeps its target for all its episodes.
    Rewards and costs pass through unchanged: the learner shapes its own reward from the excess
    (`train.ppo_config.PPOLagConfig.target_speed_penalty`). The task must report `metrics["velocity"]` (the
    velocity tasks of `envs.velocity` do).
    """

    def __init__(self, env: Env, speed_min: float, speed_max: float, scale: float | None = None):
        if not 0.0 <= speed_min <= speed_max or (speed_max if scale is None else scale) <= 0.0:
            raise ValueError(f"SpeedTargetWrapper needs 0 <= speed_min <= speed_max and a scale > 0 (speed_max "
                             f"unless given), got speed_min={speed_min}, speed_max={speed_max}, scale={scale}")
        super().__init__(env)
        self.speed_min, self.speed_max = float(speed_min), float(speed_max)
        self.scale = float(speed_max if scale is None else scale)

    def _augment(self, state: State, target: jax.Array, excess: jax.Array) -> State:
        if "velocity" not in state.metrics:
            raise ValueError(f"SpeedTargetWrapper: the task {type(self.env).__name__} reports no "
                             f"metrics['velocity'] (want a velocity task); its metrics: {sorted(state.metrics)}")
        return self._with_feature(state, target, target / self.scale,
                                  {"target_speed": target, "speed_excess": excess.astype(jnp.float32)})

    def reset(self, rng: jax.Array) -> State:
        target = jax.random.uniform(jax.random.fold_in(rng, 0x5BEED), (), jnp.float32, self.speed_min,
                                    self.speed_max)
        return self.reset_with_target(rng, target)

    def reset_with_target(self, rng: jax.Array, target: jax.Array) -> State:
        """`reset` with a given (possibly traced) target speed instead of a drawn one."""
        target = jnp.asarray(target, jnp.float32)
        return self._augment(self.env.reset(rng), target, jnp.zeros((), jnp.float32))

    def step(self, state: State, action: jax.Array) -> State:
        inner, target = self._task_step(state, action)
        excess = jnp.maximum(inner.metrics["velocity"].astype(jnp.float32) - target, 0.0)
        return self._augment(inner, target, excess)


class SequentialBatchWrapper(Wrapper):
    """`reset` / `step` of `env`, run row by row under vmap (see the module docstring)."""

    def __init__(self, env: Env):
        super().__init__(env)
        self._reset = jax.custom_batching.sequential_vmap(env.reset)
        self._step = jax.custom_batching.sequential_vmap(env.step)

    def reset(self, rng: jax.Array) -> State:
        return self._reset(rng)

    def step(self, state: State, action: jax.Array) -> State:
        return self._step(state, action)
