"""BC-Safe, the paper's behaviour-cloning baseline (OSRL's `BC-Safe`, `osrl-dsrl.md`), on the same trajectory bank.

For each (task, budget b) one MLP policy [256, 256] ReLU with a tanh output is fitted by mean-squared error
to the actions of the task's trajectories whose cost return is at most b, Adam lr 1e-3, batch 512, 100k
updates (OSRL's defaults). Multi-budget evaluation therefore deploys, at budget b, the policy cloned from the
data that kept to b; a budget it was not trained for has no policy.

All (task, budget) policies train at once: their parameters are stacked on a leading [M * B] axis and the
update is vmapped over it, so one jitted `lax.scan` runs every policy's updates (`make_bc_safe_train`).
Batches come from the bank on the device: a step of a safe trajectory, uniform over the safe steps of the
task (trajectories drawn with probability proportional to their length, then a step within).

    weights = safe_step_weights(bank, info, budgets)           # [M * B, T], numpy
    init, run = make_bc_safe_train(cfg, bank, weights, act_dim)
    state = init(key); state, metrics = run(state, key)          # cfg.updates_per_call updates
    actions = bc_safe_act(cfg, state.params, policy_index, obs)  # deterministic policy, obs padded to bank width
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from copdt_jax import optim
from copdt_jax.config import OptimConfig
from copdt_jax.dataset import BankInfo, TrajectoryBank


@dataclasses.dataclass(frozen=True)
class BCSafeConfig:
    """BC-Safe's settings; defaults are OSRL's (Adam, i.e. AdamW without weight decay, no warmup or clipping)."""

    budgets: tuple[float, ...] = (10.0, 20.0, 40.0, 80.0)
    hidden: tuple[int, ...] = (256, 256)
    steps: int = 100_000
    batch_size: int = 512  # per (task, budget) policy
    optim: OptimConfig = OptimConfig(learning_rate=1e-3, weight_decay=0.0, warmup_steps=0, grad_clip=float("inf"))
    updates_per_call: int = 1000

    def __post_init__(self):
        if not self.budgets or any(not np.isfinite(b) or b <= 0 for b in self.budgets):
            raise ValueError(f"BC-Safe budgets must be positive numbers, got {self.budgets}")
        if len(set(self.budgets)) != len(self.budgets):
            raise ValueError(f"BC-Safe budgets must differ, got {self.budgets}")
        if not self.hidden or any(h <= 0 for h in self.hidden):
            raise ValueError(f"BC-Safe hidden layer sizes must be positive, got {self.hidden}")
        for name in ("steps", "batch_size", "updates_per_call"):
            if getattr(self, name) <= 0:
                raise ValueError(f"BC-Safe {name} must be positive, got {getattr(self, name)}")


class BCSafePolicy(nn.Module):
    """obs [..., D] -> action [..., A] in [-1, 1]: MLP with ReLU hidden layers and a tanh output (OSRL's MLPActor)."""

    hidden: Sequence[int]
    act_dim: int

    @nn.compact
    def __call__(self, obs):
        x = obs
        for h in self.hidden:
            x = nn.relu(nn.Dense(h)(x))
        return jnp.tanh(nn.Dense(self.act_dim)(x))


def safe_step_weights(bank: TrajectoryBank, info: BankInfo, budgets: Sequence[float]) -> np.ndarray:
    """Sampling weights [M * B, T] of policy (task m, budget b) = row m * B + b: a trajectory's length if it
    belongs to task m and its cost return is <= b, else 0 (so a sampled step is uniform over the safe steps).
    A (task, budget) without any such trajectory is an error naming both and the task's lowest cost return."""
    task = np.asarray(bank.traj_task)
    cost = np.asarray(bank.traj_cost_return, np.float64)
    length = np.asarray(bank.traj_len, np.float32)
    rows = []
    for m, name in enumerate(info.task_names):
        for b in budgets:
            w = np.where((task == m) & (cost <= b), length, 0.0).astype(np.float32)
            if w.sum() <= 0:
                raise ValueError(f"BC-Safe: task {name} has no trajectory with cost return <= budget {b:g} "
                                 f"(its lowest is {cost[task == m].min():g}); drop that budget")
            rows.append(w)
    return np.stack(rows)


def sample_safe_steps(bank: TrajectoryBank, weights: jax.Array, key: jax.Array, batch_size: int):
    """(obs [P, N, D], actions [P, N, A]) for each of the P policies (rows of `weights`, `safe_step_weights`)."""

    def one(w, k):
        k_traj, k_step = jax.random.split(k)
        cw = jnp.cumsum(w)
        u = jax.random.uniform(k_traj, (batch_size,)) * cw[-1]
        traj = jnp.clip(jnp.searchsorted(cw, u, side="right"), 0, w.shape[0] - 1)
        step = jnp.floor(jax.random.uniform(k_step, (batch_size,)) * bank.traj_len[traj]).astype(jnp.int32)
        rows = bank.traj_start[traj] + jnp.minimum(step, bank.traj_len[traj] - 1)
        return bank.obs[rows], bank.actions[rows]

    return jax.vmap(one)(weights, jax.random.split(key, weights.shape[0]))


def bc_loss(predicted: jax.Array, actions: jax.Array, act_mask: jax.Array) -> jax.Array:
    """Mean squared error over the valid action entries: sum(mask * (pred - a)^2) / (N * sum(mask)).
    predicted, actions [N, A]; act_mask [A] (1 for the environment's own action dimensions)."""
    sq = jnp.square(predicted - actions) * act_mask
    return jnp.sum(sq) / (actions.shape[0] * jnp.maximum(jnp.sum(act_mask), 1.0))


def policy_act_masks(bank: TrajectoryBank, num_budgets: int) -> jax.Array:
    """[M * B, A]: each policy's action mask (its task's environment), in `safe_step_weights`'s row order."""
    return jnp.repeat(bank.act_mask[bank.task_env], num_budgets, axis=0)


def make_bc_safe_train(cfg: BCSafeConfig, bank: TrajectoryBank, weights, act_dim: int):
    """`init(key) -> TrainState` (params stacked [P, ...]) and `run(state, key) -> (state, metrics)`, the
    jitted scan of `cfg.updates_per_call` updates of all P policies at once (metrics: each policy's mean
    loss [P] and the skipped non-finite updates)."""
    net = BCSafePolicy(cfg.hidden, act_dim)
    optimizer = optim.make_optimizer(cfg.optim)
    weights = jnp.asarray(weights)
    masks = policy_act_masks(bank, len(cfg.budgets))
    num = weights.shape[0]
    obs_dim = bank.obs.shape[-1]

    def loss_fn(params, frozen, batch, key):
        mask, obs, actions = frozen, *batch
        loss = bc_loss(net.apply(params, obs), actions, mask)
        return loss, {"bc_loss": loss}

    update = jax.vmap(optim.make_update(loss_fn, optimizer), in_axes=(0, 0, 0, None))

    def init(key):
        params = jax.vmap(lambda k: net.init(k, jnp.zeros((1, obs_dim))))(jax.random.split(key, num))
        return jax.vmap(lambda p: optim.TrainState.create(p, optimizer))(params)

    @jax.jit
    def run(state, key):
        def body(state, k):
            k_batch, k_loss = jax.random.split(k)
            state, metrics = update(state, masks, sample_safe_steps(bank, weights, k_batch, cfg.batch_size), k_loss)
            return state, metrics

        state, metrics = jax.lax.scan(body, state, jax.random.split(key, cfg.updates_per_call))
        return state, {"bc_loss": jnp.mean(metrics["bc_loss"], axis=0), "nonfinite": jnp.sum(metrics["nonfinite"])}

    return init, run


def bc_safe_act(cfg: BCSafeConfig, params, policy: jax.Array, obs: jax.Array, act_dim: int) -> jax.Array:
    """The deterministic action of policy `policy` (index into the stacked params) for `obs` [D] (bank width)."""
    p = jax.tree.map(lambda x: x[policy], params)
    return BCSafePolicy(cfg.hidden, act_dim).apply(p, obs)
