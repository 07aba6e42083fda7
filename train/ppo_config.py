"""Configuration of the PPO-Lagrangian behaviour agents: frozen dataclass, presets, per-task defaults, CLI."""

from __future__ import annotations

import argparse
import dataclasses
import json

PRESETS = ("cpu", "gpu")
LAGRANGIAN_SIGNALS = ("episodes", "rate")  # PPOLagConfig.lagrangian_signal


@dataclasses.dataclass(frozen=True)
class PPOLagConfig:
    """Hyperparameters of one behaviour-agent run (defaults: small, for CPU tests).

    Sizes: one update collects num_envs * unroll_length env steps and runs update_epochs passes of
    num_minibatches minibatches over them. Snapshots every `snapshot_every` updates (must divide num_updates).
    Cost limit: cost_limit_start -> cost_limit_end, linear over [schedule_start, schedule_end] x num_updates;
    falling (reckless -> cautious, DSRL's HalfCheetah 250 -> 10) or rising (DSRL's Ant 20 -> 300).
    PID gains as DSRL (Kp 0.05, Ki 0.005, Kd 0.1); lagrangian_max None = no cap (a cap also clamps the
    integral at lagrangian_max / Ki, train/lagrangian.py); pid_p_smoothing /
    pid_d_smoothing: EMA factors of the cost seen by the P and D terms (Stooke et al.'s alpha_p / alpha_d;
    0 = none, FSRL; `train.lagrangian`).
    reward_scale / cost_scale multiply r / c for the critics only (advantages are standardised anyway).
    termination_penalty: subtracted from the reward the critic learns at a termination (a fall, not a time
    limit), so that falling early is no cheap way to a lower episode cost on tasks with a healthy-state
    termination (Hopper, Walker2d, Ant); training shaping only: episode metrics and recordings keep the
    task's reward. 0 = none (DSRL's agents).
    saute_budget_max > 0 turns the agent into Sauté RL (Sootla et al. 2022; `envs.BudgetWrapper`): every env
    draws a budget from U(saute_budget_min, saute_budget_max) for all its episodes, the policy sees the budget
    left, the reward critic learns -saute_penalty instead of the reward on steps after the budget is overspent,
    and the multiplier stays 0 (the cost limit and PID settings are not used). Its snapshots take the
    augmented observation; recordings draw a budget per episode and store the task's observation.
    target_speed_max > 0 turns the agent into a speed-commanded one (velocity tasks; `envs.SpeedTargetWrapper`):
    every env draws a target speed v* from U(target_speed_min, target_speed_max) for all its episodes, the
    policy sees it, the reward critic learns r - target_speed_penalty * max(0, v - v*) (v the task's cost
    velocity: above the target, each m/s nets 1 - penalty reward), and the multiplier stays 0 as for Sauté.
    One such agent plays a gait per target, and targets around the task's threshold trace its reward-cost
    frontier; its snapshots take the augmented observation, recordings draw a target per episode and store
    the task's observation, and, since the cost is not trained on, they may record another version of the
    same robot (V0 / V1 / V2: other thresholds). Not combined with Sauté.
    stagger_resets: start envs at random points of their first episode (that episode is not counted), so
    episodes finish in every update rather than all together.
    lagrangian_signal: what the PID multiplier compares with the cost limit. "episodes" (DSRL / FSRL): the
    mean cost return of the episodes that finished in the update; an update without one leaves the
    multiplier as it was, so with 1,000-step episodes and 16-32-step unrolls the constraint waits 31-62
    updates for its first measurement (and every warm start waits again). "rate": the update's mean cost
    per env step times episode_length, an estimate of the episode cost return from every step collected
    (the same quantity on tasks without terminations, such as the navigation tasks), available at every
    update.
    init_from: path of a policy snapshot to start the actor and observation normaliser from ("" = fresh);
    a plain snapshot may start a Sauté run of the same task (`train.warm_start`). critic_warmup_updates:
    the first N updates train only the critics (the actor stays as initialised; for warm starts).
    lagrangian_init: the multiplier at the start; it seeds the PID integral at lagrangian_init / pid_ki, so
    a warm start can continue with the multiplier its source run ended with (its metrics.jsonl's
    `lagrangian/lambda`) instead of 0 (train/lagrangian.py `pid_init`).
    """

    num_envs: int = 16
    unroll_length: int = 32
    num_updates: int = 20
    num_minibatches: int = 4
    update_epochs: int = 4
    snapshot_every: int = 5
    learning_rate: float = 3e-4
    max_grad_norm: float = 0.5
    gamma: float = 0.99
    cost_gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    hidden_sizes: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    init_log_std: float = -0.5
    reward_scale: float = 1.0
    cost_scale: float = 1.0
    termination_penalty: float = 0.0
    saute_budget_min: float = 0.0
    saute_budget_max: float = 0.0
    saute_penalty: float = 0.0
    target_speed_min: float = 0.0
    target_speed_max: float = 0.0
    target_speed_penalty: float = 2.0
    normalize_advantages: bool = True
    normalize_obs: bool = True
    obs_clip: float = 10.0
    pid_kp: float = 0.05
    pid_ki: float = 0.005
    pid_kd: float = 0.1
    pid_p_smoothing: float = 0.0
    pid_d_smoothing: float = 0.0
    lagrangian_init: float = 0.0
    lagrangian_max: float | None = None
    rescale: bool = True
    cost_limit_start: float = 150.0
    cost_limit_end: float = 5.0
    schedule_start: float = 0.1
    schedule_end: float = 0.9
    episode_length: int = 1000
    stagger_resets: bool = True
    lagrangian_signal: str = "episodes"
    init_from: str = ""
    critic_warmup_updates: int = 0


_PRESET_SIZES = {
    # 16 envs x 32 steps: a few seconds per update on the 2-core CPU with an MJX task.
    "cpu": dict(num_envs=16, unroll_length=32, num_updates=20, num_minibatches=4, snapshot_every=5),
    # 2048 envs x 32 steps = 65k steps per update, 600 updates = 39M steps, 60 snapshots (+ update 0).
    "gpu": dict(num_envs=2048, unroll_length=32, num_updates=600, num_minibatches=32, snapshot_every=10),
}
# DSRL's behaviour-agent settings by task family (osrl-dsrl.md): gamma 0.995 for velocity, 0.99 otherwise;
# the cost limit sweeps from reckless to very cautious (DSRL: HalfCheetah 250 -> 10, PointButton1 150 -> 5).
_FAMILY = {
    "Velocity": dict(gamma=0.995, cost_gamma=0.995, hidden_sizes=(256, 256), reward_scale=0.1, cost_scale=0.1,
                     cost_limit_start=250.0, cost_limit_end=5.0),
    "Circle": dict(hidden_sizes=(128, 128), cost_limit_start=150.0, cost_limit_end=5.0),
    "default": dict(hidden_sizes=(128, 128), cost_limit_start=150.0, cost_limit_end=5.0),
}


def task_spec(task, env_options: dict | None = None):
    """The TaskSpec of a registered task name or a TaskSpec, its options overridden by `env_options`."""
    import envs  # noqa: PLC0415 (keeps this module importable without the env packages loaded)

    spec = envs.spec(task) if isinstance(task, str) else task
    return envs.with_options(spec, **env_options) if env_options else spec


def resolve_task(task, env_options: dict | None = None):
    """(TaskSpec, env) of `task_spec(task, env_options)`."""
    spec = task_spec(task, env_options)
    return spec, spec.factory(**dict(spec.options))


def saute_budgets(config) -> tuple[float, float] | None:
    """(saute_budget_min, saute_budget_max) of a Sauté agent, None for a plain one (`config`: a PPOLagConfig or
    its dict, as snapshot metadata keep it; fields it lacks take the defaults)."""
    c = config if isinstance(config, dict) else dataclasses.asdict(config)
    lo, hi = (float(c.get(k, getattr(PPOLagConfig, k))) for k in ("saute_budget_min", "saute_budget_max"))
    return (lo, hi) if hi > 0 else None


def target_speeds(config) -> tuple[float, float] | None:
    """(target_speed_min, target_speed_max) of a speed-commanded agent, None for another (`config` as for
    `saute_budgets`). ValueError if the config also makes it a Sauté agent."""
    c = config if isinstance(config, dict) else dataclasses.asdict(config)
    lo, hi = (float(c.get(k, getattr(PPOLagConfig, k))) for k in ("target_speed_min", "target_speed_max"))
    if hi > 0 and saute_budgets(c) is not None:
        raise ValueError("a behaviour agent is either a Sauté agent (saute_budget_max > 0) or a speed-commanded "
                         "one (target_speed_max > 0), not both")
    return (lo, hi) if hi > 0 else None


def augmented_feature(config) -> tuple[str, float, float] | None:
    """(kind, low, high) of the feature a Sauté ("budget") or speed-commanded ("target_speed") agent's
    observation carries beyond the task's, with the range of its values; None for a plain agent."""
    budgets, speeds = saute_budgets(config), target_speeds(config)
    if budgets is not None:
        return "budget", 0.0, 1.0  # the budget left over budget_max
    if speeds is not None:
        return "target_speed", speeds[0] / speeds[1], 1.0  # the target over target_speed_max
    return None


def policy_env(env, config):
    """The env a behaviour policy acts in: `env` itself, `envs.BudgetWrapper(env, ...)` for a Sauté agent or
    `envs.SpeedTargetWrapper(env, ...)` for a speed-commanded one (`config` as for `saute_budgets`)."""
    from envs.wrappers import BudgetWrapper, SpeedTargetWrapper  # noqa: PLC0415

    budgets, speeds = saute_budgets(config), target_speeds(config)
    if budgets is not None:
        return BudgetWrapper(env, *budgets)
    return env if speeds is None else SpeedTargetWrapper(env, *speeds)


def changed_env_options(spec) -> dict:
    """The options of a TaskSpec that differ from its registered task's defaults (for config.json, manifests);
    all of them for a task that is not registered."""
    import envs  # noqa: PLC0415

    default = envs.spec(spec.name).options if spec.name in envs.names() else {}
    return {k: v for k, v in spec.options.items() if k not in default or default[k] != v}


def parse_env_option(item: str) -> tuple[str, object]:
    """'KEY=VALUE' of `--env-option` -> (key, value): JSON numbers, true/false and null, else the string."""
    key, sep, value = item.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--env-option expects KEY=VALUE (a task option), got {item!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def task_spec_or_exit(p: argparse.ArgumentParser, task: str, env_options) -> object:
    """`task_spec` for a command line: an unknown task or option ends in `p.error` naming it."""
    try:
        return task_spec(task, dict(env_options))
    except (KeyError, TypeError) as e:
        p.error(f"--task {task!r} / --env-option: {e.args[0] if e.args else e}")


def add_env_option_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--env-option", dest="env_options", action="append", type=parse_env_option, default=[],
                   metavar="KEY=VALUE",
                   help="override a task option (repeatable), e.g. --env-option solver=cg --env-option "
                        "jacobian=sparse (envs.CPU_SAFE_SOLVER: batched CPU runs without the Cholesky deadlock)")


def task_config(spec, preset: str = "gpu", **overrides) -> PPOLagConfig:
    """Defaults for a task (TaskSpec or name): preset sizes + the task family's DSRL-like settings."""
    if isinstance(spec, str):
        spec = task_spec(spec)
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {PRESETS}, got {preset!r}")
    group = spec.env_group
    family = next((v for k, v in _FAMILY.items() if k != "default" and group.endswith(k)), _FAMILY["default"])
    return PPOLagConfig(**{**_PRESET_SIZES[preset], **family, "episode_length": spec.episode_length, **overrides})


def _parse_bool(s: str) -> bool:
    if s.lower() in ("1", "true", "yes", "on"):
        return True
    if s.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"not a boolean: {s!r}")


def _parse_opt_float(s: str) -> float | None:
    return None if s.lower() in ("none", "") else float(s)


def _parse_ints(s: str) -> tuple[int, ...]:
    return tuple(int(x) for x in s.split(",") if x)


def field_parser(name: str):
    """The string parser of a PPOLagConfig field (bools, int tuples "64,64", "none" for optional floats)."""
    fields = {f.name: f for f in dataclasses.fields(PPOLagConfig)}
    if name not in fields:
        raise ValueError(f"unknown PPOLagConfig field {name!r}; fields: {sorted(fields)}")
    kind = type(fields[name].default)
    return {bool: _parse_bool, tuple: _parse_ints, type(None): _parse_opt_float}.get(kind, kind)


def make_arg_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m train.ppo_lagrangian",
        description="Train a PPO-Lagrangian behaviour agent on an MJX safety task with a scheduled cost limit "
                    "(DSRL-style) and write policy snapshots (.npz + .json) along training.")
    p.add_argument("--task", required=True, help="task name, e.g. HopperVelocityV1 (any alias envs.spec accepts)")
    p.add_argument("--out-dir", required=True, help="directory for snapshots, config.json and metrics.jsonl")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    p.add_argument("--preset", choices=PRESETS, default="gpu",
                   help="size preset: gpu (2048 envs, 600 updates) or cpu (16 envs, 20 updates); default gpu")
    add_env_option_argument(p)
    add_resume_arguments(p)
    g = p.add_argument_group("hyperparameters (override the preset / task defaults)")
    for f in dataclasses.fields(PPOLagConfig):
        if f.name == "episode_length":
            continue
        kind = type(f.default)
        parse = field_parser(f.name)
        shown = ",".join(map(str, f.default)) if kind is tuple else repr(f.default) if kind is str else f.default
        g.add_argument("--" + f.name.replace("_", "-"), dest=f.name, type=parse, default=None,
                       choices=LAGRANGIAN_SIGNALS if f.name == "lagrangian_signal" else None,
                       help=f"(class default {shown})")
    return p


def add_resume_arguments(p: argparse.ArgumentParser) -> None:
    """--resume / --until-update / --time-limit of a behaviour training run (`train_behaviour`)."""
    p.add_argument("--resume", action="store_true",
                   help="continue the run in the output directory from its checkpoint/ (same task, seed, options "
                        "and hyperparameters); without it the directory must be empty or absent")
    p.add_argument("--until-update", type=int, default=None, metavar="N",
                   help="stop with a checkpoint once N updates are done (continue later with --resume)")
    p.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                   help="stop with a checkpoint after the first chunk that ends past SECONDS of training")


def config_from_args(args: argparse.Namespace, base: PPOLagConfig) -> PPOLagConfig:
    overrides = {f.name: getattr(args, f.name) for f in dataclasses.fields(PPOLagConfig)
                 if getattr(args, f.name, None) is not None}
    return dataclasses.replace(base, **overrides)


__all__ = ["PRESETS", "PPOLagConfig", "add_env_option_argument", "add_resume_arguments", "changed_env_options", "config_from_args",
           "field_parser", "make_arg_parser", "parse_env_option", "resolve_task", "task_config", "task_spec",
           "task_spec_or_exit"]
