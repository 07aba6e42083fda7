"""Batched evaluation of a trained CoPDT model on the MJX tasks across budgets (the paper's protocol).

    results = evaluate(model, budgets=(10, 20, 40, 80), episodes=20, seeds=(0, 1, 2))

For each task, one jitted rollout vmaps all (budget, seed, episode) episodes with the CoPDT deployment step
inside the graph (X RTG samples and their beta_t-quantile per step, per episode); tasks of different MJX
models run one after another. Episodes are run in chunks of at most `max_parallel`, each chunk split over
the devices of `mesh` (default: all visible devices; see `eval.rollout`).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import envs
from copdt_jax import bc_safe, compiled_code, sharding
from copdt_jax.policy import EpisodeInput, make_policy
from eval import report
from eval.rollout import make_batched_rollout, run_in_chunks

# The paper's three settings (Section 4): which budgets a run is evaluated on.
SETTINGS = {
    "single-constraint-multi-budget": dict(budgets=(10.0, 20.0, 40.0, 80.0),
                                           doc="one model per task, budgets 10/20/40/80"),
    "multi-constraint-single-budget": dict(budgets=(10.0,), doc="one model for all tasks, budget 10"),
    "multi-constraint-multi-budget": dict(budgets=(10.0, 20.0, 40.0, 80.0),
                                          doc="one model for all tasks, budgets 10/20/40/80"),
}

ENV_BATCHING = ("vmap", "sequential")
RTG_SOURCES = ("cprtg", "fixed")


@dataclasses.dataclass(frozen=True)
class EvalOptions:
    """What to evaluate and how. beta_start / beta_end / action / num_rtg_samples override the model's
    DeployConfig (Eq. 10's schedule falls from beta_start at the full budget to beta_end once it is spent, so
    beta_start sets the CPRTG quantile until cost is incurred, beta_end after).

    rtg: where the DT's RTG token comes from. None: the model's own mode; "cprtg": q_phi's beta-quantile
    (Algorithm 2; needs a model trained with q_phi); "fixed": CDT's hand-set target return, decreased by the
    rewards received (OSRL's rollout), the target at budget b being the best reward return of the task's data
    at cost <= b (`target_returns`). "fixed" on a CoPDT model is the W/o CP ablation at deployment, without
    retraining: the same DT, given oracle targets in place of the CPRTG tokens."""

    budgets: tuple[float, ...] = (10.0, 20.0, 40.0, 80.0)
    episodes: int = 20
    seeds: tuple[int, ...] = (0, 1, 2)
    tasks: tuple[str, ...] | None = None  # None: every task of the model
    beta_end: float | None = None
    beta_start: float | None = None
    action: str | None = None  # "mean" | "sample"
    num_rtg_samples: int | None = None
    rtg: str | None = None  # None | "cprtg" | "fixed"
    max_parallel: int = 4096
    episode_length: int | None = None  # None: each task's own time limit
    # "vmap": the env step is vectorised over episodes; "sequential": rows one after another inside the graph
    # (envs.SequentialBatchWrapper: the workaround for jaxlib 0.10.x's batched-Cholesky deadlock on small CPUs)
    env_batching: str = "vmap"


def _validate_numbers(values: Sequence, what: str, plural: str, accept: Callable[[float], bool],
                      expected: str, unique: bool = False) -> tuple[float, ...]:
    """`values` as floats, each accepted by `accept` (else a ValueError naming the value and `expected`)."""
    out = []
    for x in values:
        try:
            v = float(x)
        except (TypeError, ValueError):
            raise ValueError(f"{what} {x!r} is not a number") from None
        if not accept(v):
            raise ValueError(f"{what} {x!r} must be {expected}")
        if unique and v in out:
            raise ValueError(f"{what} {v} is given twice")
        out.append(v)
    if not out:
        raise ValueError(f"no {plural} given")
    return tuple(out)


def validate_budgets(budgets: Sequence) -> tuple[float, ...]:
    """Cost budgets as positive finite floats."""
    return _validate_numbers(budgets, "budget", "budgets", lambda v: np.isfinite(v) and v > 0, "a positive number")


def validate_beta_ends(beta_ends: Sequence) -> tuple[float, ...]:
    """beta_end values (Eq. 10: the quantile level the schedule ends at) as floats in [0, 1], each once."""
    return _validate_numbers(beta_ends, "beta_end", "beta_end values", lambda v: 0.0 <= v <= 1.0,
                             "a quantile level in [0, 1]", unique=True)


def target_returns(model, task_index: int, budgets: Sequence[float]) -> np.ndarray:
    """Hand-set RTG targets (cprtg.mode "fixed": W/o CP, MTCDT) re-derived from the data: the best reward
    return among the task's trajectories with cost return <= budget (the best overall if none is)."""
    d = model.deploy
    sel = np.asarray(d["traj_task"]) == task_index
    ret, cost = np.asarray(d["traj_return"])[sel], np.asarray(d["traj_cost_return"])[sel]
    return np.array([ret[cost <= b].max() if (cost <= b).any() else ret.max() for b in budgets], np.float32)


def deployed_config(model, opts: EvalOptions):
    """The model's config as `opts` deploys it (DeployConfig overrides; cprtg.mode "fixed" under rtg "fixed")."""
    d = model.config.deploy
    changes = {k: v for k, v in dict(beta_end=opts.beta_end, beta_start=opts.beta_start, action=opts.action,
                                     num_rtg_samples=opts.num_rtg_samples).items() if v is not None}
    if opts.beta_start is not None:
        _validate_numbers([opts.beta_start], "beta_start", "beta_start", lambda v: 0.0 <= v <= 1.0,
                          "a quantile level in [0, 1]")
    cfg = model.config.replace(deploy=dataclasses.replace(d, **changes))
    if opts.rtg is None:
        return cfg
    if opts.rtg not in RTG_SOURCES:
        raise ValueError(f"rtg must be one of {RTG_SOURCES}, got {opts.rtg!r}")
    if opts.rtg == "fixed":
        return cfg.replace(cprtg=dataclasses.replace(cfg.cprtg, mode="fixed"))
    if model.config.cprtg.mode == "fixed":
        raise ValueError(f"rtg 'cprtg' needs a model trained with q_phi; this one was trained with cprtg.mode "
                         f"'fixed' (no q_phi): use rtg 'fixed'")
    return cfg


def _check_schedule(deploy, betas) -> None:
    """Eq. 10's schedule falls from beta_start to beta_end: a beta_end above beta_start is refused (the
    "constant" form, W/o CD, uses beta_end alone)."""
    if deploy.beta_form != "constant":
        above = [float(b) for b in betas if b > deploy.beta_start]
        if above:
            raise ValueError(f"beta_end {above[0]:g} is above beta_start {deploy.beta_start:g}: the CPRTG quantile "
                             f"schedule (Eq. 10) falls from beta_start to beta_end; lower beta_end or raise beta_start")


def _without_beta_end(cfg, model):
    """`cfg` with the model's own beta_end: the rollout takes beta_end as an input (one compile a sweep)."""
    return cfg.replace(deploy=dataclasses.replace(cfg.deploy, beta_end=model.config.deploy.beta_end))


@functools.lru_cache(maxsize=32)
def _task_rollout(networks, cfg, task: str, length: int, act_size: int, obs_mask_key, act_mask_key, mesh=None,
                  env_batching: str = "vmap"):
    """The jitted batched rollout of one task (cached: repeated evaluations do not recompile).

    Task constants (prompt, env index, RTG scale) travel in the broadcast `params` argument
    {"model", "prompt", "env", "scale"} so that the traced graph holds no per-task arrays, and beta_end in
    the per-episode inputs, so that `cfg` (the cache key) holds none of it: a beta sweep compiles once.
    """
    obs_mask, act_mask = np.asarray(obs_mask_key[1]).reshape(obs_mask_key[0]), np.asarray(act_mask_key[1]).reshape(act_mask_key[0])
    init, act = make_policy(networks, cfg, obs_mask, act_mask)

    def task_init(p, ep, key):
        return init(p["model"], EpisodeInput(budget=ep["budget"], env=p["env"], reward_scale=p["scale"],
                                             prompt=p["prompt"], target_return=ep["target_return"],
                                             rtg_low=p["rtg_low"], rtg_high=p["rtg_high"],
                                             beta_end=ep["beta_end"]), key)

    def task_act(p, state, obs, last_cost, key, last_reward=0.0):
        action, state = act(p["model"], state, obs, last_cost, key, last_reward=last_reward)
        return action[:act_size], state

    env = envs.make(task)
    env = envs.SequentialBatchWrapper(env) if env_batching == "sequential" else env
    return make_batched_rollout(env, task_init, task_act, length, pass_reward=cfg.cprtg.mode == "fixed", mesh=mesh)


def _hashable(x) -> tuple:
    x = np.asarray(x)
    return (x.shape, tuple(x.ravel().tolist()))


def _episode_grid(task_index: int, num_budgets: int, opts: EvalOptions, num_betas: int = 1):
    """Every (beta_end, budget, seed, episode) of a task, flattened in that order: the four index arrays and
    each episode's key, fold_in(seed, task, budget, episode) (the same episodes for every policy evaluated)."""
    grid_k, grid_b, grid_s, grid_e = (g.ravel() for g in np.meshgrid(
        np.arange(num_betas), np.arange(num_budgets), np.asarray(opts.seeds), np.arange(opts.episodes),
        indexing="ij"))
    keys = jax.vmap(lambda s, b, e: jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(
        jax.random.PRNGKey(s), task_index), b), e))(jnp.asarray(grid_s), jnp.asarray(grid_b), jnp.asarray(grid_e))
    return grid_k, grid_b, grid_s, grid_e, keys


def _budgets_and_mesh(opts: EvalOptions, mesh):
    """The validated budgets of `opts` (its env_batching checked too) and the mesh (default: every device)."""
    budgets = validate_budgets(opts.budgets)
    if opts.env_batching not in ENV_BATCHING:
        raise ValueError(f"env_batching must be one of {ENV_BATCHING}, got {opts.env_batching!r}")
    return budgets, sharding.make_mesh() if mesh is None else mesh


def _task_spec(model, name: str):
    """The MJX task's spec, checked against the sizes the model was trained on."""
    const = model.tasks[model.task_index(name)]
    spec = envs.spec(const.task)
    if spec.observation_size != const.obs_dim or spec.action_size != const.act_dim:
        raise ValueError(f"task {name}: the environment has obs/act sizes {spec.observation_size}/{spec.action_size}, "
                         f"the model was trained on {const.obs_dim}/{const.act_dim}")
    return spec


def evaluate(model, opts: EvalOptions = EvalOptions(), report_fn: Callable[[str], None] = print,
             mesh=None, beta_ends: Sequence[float] | None = None) -> list[dict]:
    """Runs the protocol; returns one row per episode (see `eval.report.episode_rows`).

    mesh: the `jax.sharding.Mesh` whose devices share the episodes (`copdt_jax.sharding.make_mesh`);
    None: all visible devices. The returns do not depend on the device count.
    beta_ends: several beta_end values evaluated together, their episodes in the same batches (rows in
    this order; each value sees the same episode keys); None: opts.beta_end, else the model's.
    """
    budgets, mesh = _budgets_and_mesh(opts, mesh)
    cfg = deployed_config(model, opts)
    betas = np.asarray(validate_beta_ends((cfg.deploy.beta_end,) if beta_ends is None else beta_ends), np.float64)
    _check_schedule(cfg.deploy, betas)
    names = opts.tasks or tuple(t.task for t in model.tasks)
    rows = []
    for name in names:
        compiled_code.release_if_near_limit()  # each task compiles its own roll-out: see copdt_jax.compiled_code
        m = model.task_index(name)
        const = model.tasks[m]
        spec = _task_spec(model, name)
        length = opts.episode_length or spec.episode_length
        rollout = _task_rollout(model.networks, _without_beta_end(cfg, model), const.task, length,
                                spec.action_size, _hashable(model.deploy["obs_mask"]),
                                _hashable(model.deploy["act_mask"]), mesh, opts.env_batching)
        task_params = {"model": model.params, "prompt": jax.tree.map(lambda x: x[m], model.deploy["prompts"]),
                       "env": model.deploy["task_env"][m], "scale": model.deploy["reward_scale"][m],
                       # RTG-token support (models saved before it existed have none: no clip)
                       **{k: model.deploy[k][m] if k in model.deploy else None
                          for k in ("rtg_low", "rtg_high")}}
        grid_k, grid_b, grid_s, grid_e, keys = _episode_grid(m, len(budgets), opts, len(betas))
        budget_vals = np.asarray(budgets, np.float32)[grid_b]
        targets = target_returns(model, m, budgets)[grid_b]
        inputs = {"budget": jnp.asarray(budget_vals), "target_return": jnp.asarray(targets),
                  "beta_end": jnp.asarray(betas[grid_k], jnp.float32)}
        t0 = time.perf_counter()
        stats = run_in_chunks(rollout, task_params, inputs, keys, opts.max_parallel, mesh=mesh)
        dt = time.perf_counter() - t0
        rows += report.episode_rows(name, budget_vals, grid_s, grid_e, stats.reward_return, stats.cost_return,
                                    stats.length, rmin=const.rmin, rmax=const.rmax, action_mode=cfg.deploy.action,
                                    beta_end=betas[grid_k])
        _report_task(report_fn, name, len(keys), length, mesh, dt, stats)
    return rows


def _report_task(report_fn, name, num_episodes, length, mesh, seconds, stats) -> None:
    report_fn(f"[eval] {name}: {num_episodes} episodes x {length} steps on {sharding.device_count(mesh)} device(s) "
              f"in {seconds:.1f} s (compile included), "
              f"mean cost {np.mean(stats.cost_return):.1f}, mean return {np.mean(stats.reward_return):.1f}")


@functools.lru_cache(maxsize=32)
def _bc_safe_rollout(cfg, task: str, length: int, obs_dim: int, act_dim: int, mesh=None, env_batching: str = "vmap"):
    """The jitted batched rollout of BC-Safe's policies on one task: each episode acts with the policy whose
    index it carries (its budget's), on the observation zero-padded to the model's width."""
    spec = envs.spec(task)

    def init(params, ep, key):
        return ep["policy"]

    def act(params, policy, obs, last_cost, key):
        obs = jnp.pad(obs, (0, obs_dim - spec.observation_size))
        return bc_safe.bc_safe_act(cfg, params, policy, obs, act_dim)[:spec.action_size], policy

    env = envs.make(task)
    env = envs.SequentialBatchWrapper(env) if env_batching == "sequential" else env
    return make_batched_rollout(env, init, act, length, mesh=mesh)


def evaluate_bc_safe(model, opts: EvalOptions = EvalOptions(), report_fn: Callable[[str], None] = print,
                     mesh=None) -> list[dict]:
    """The protocol of `evaluate` for a BC-Safe baseline (`train.bc_safe.BCSafeModel`): at budget b each
    episode acts with the policy cloned from the task's data within b, on the same episode keys as CoPDT's.
    The CoPDT deployment options (beta, action, RTG samples, rtg) do not apply and are refused."""
    given = [k for k in ("beta_end", "beta_start", "action", "num_rtg_samples", "rtg") if getattr(opts, k) is not None]
    if given:
        raise ValueError(f"BC-Safe has no CPRTG or RTG token: option(s) {', '.join(given)} do not apply to it")
    budgets, mesh = _budgets_and_mesh(opts, mesh)
    rows = []
    for name in opts.tasks or tuple(t.task for t in model.tasks):
        compiled_code.release_if_near_limit()
        m = model.task_index(name)
        const, spec = model.tasks[m], _task_spec(model, name)
        length = opts.episode_length or spec.episode_length
        policies = np.array([model.policy_index(m, b) for b in budgets], np.int32)
        rollout = _bc_safe_rollout(model.config, const.task, length, model.obs_dim, model.act_dim, mesh,
                                   opts.env_batching)
        _, grid_b, grid_s, grid_e, keys = _episode_grid(m, len(budgets), opts)
        t0 = time.perf_counter()
        stats = run_in_chunks(rollout, model.params, {"policy": jnp.asarray(policies[grid_b])}, keys,
                              opts.max_parallel, mesh=mesh)
        budget_vals = np.asarray(budgets, np.float32)[grid_b]
        rows += report.episode_rows(name, budget_vals, grid_s, grid_e, stats.reward_return, stats.cost_return,
                                    stats.length, rmin=const.rmin, rmax=const.rmax, action_mode="mean")
        _report_task(report_fn, name, len(keys), length, mesh, time.perf_counter() - t0, stats)
    return rows


def beta_sweep(model, beta_ends: Sequence[float], opts: EvalOptions = EvalOptions(),
               report_fn: Callable[[str], None] = print, mesh=None) -> list[dict]:
    """Normalised reward/cost per task for each beta_end (paper Fig. 7), without retraining.

    beta_end is an input of the rollout, so every beta_end runs in the same batches of one compiled rollout
    (`evaluate(..., beta_ends=)`), on the same episode keys.
    """
    betas = validate_beta_ends(beta_ends)
    rows = evaluate(model, opts, report_fn, mesh=mesh, beta_ends=betas)
    points = []
    for b in betas:
        for t in report.summarize([r for r in rows if r["beta_end"] == b])["per_task"]:
            points.append(dict(task=t["task"], beta_end=b, normalized_reward=t["normalized_reward"],
                               normalized_cost=t["normalized_cost"]))
    return points
