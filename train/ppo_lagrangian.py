"""PPO-Lagrangian behaviour agents over vmapped MJX tasks, with DSRL's scheduled cost limit.

`make_train(env, config) -> train(key)` is pure and jittable (purejaxrl-style): `lax.scan` over chunks of
`snapshot_every` updates, each a `lax.scan` over updates; it returns the final `TrainState`, per-update
metrics [C, S] and one stacked policy snapshot per chunk [C]. The host driver `train_behaviour` jits the
same `init` / `chunk` functions once, runs chunk after chunk, prints progress and writes each snapshot as a
small .npz + JSON (`train.snapshots`).

One update: unroll `unroll_length` steps of `num_envs` envs (Brax's VmapWrapper + EpisodeWrapper +
AutoResetWrapper); GAE for the reward and the cost critic (truncations bootstrap from the true next state;
a termination costs the reward critic `termination_penalty`; a Sauté agent's critic sees -saute_penalty
on the steps after its budget is overspent, a speed-commanded agent's r - target_speed_penalty * (speed above
its target));
PID step of lambda from the mean cost return of the episodes finished in this unroll against the current
cost limit (skipped if none finished); `update_epochs` x `num_minibatches` PPO steps on
(A_r - lambda * A_c) / (1 + lambda); then the observation normaliser absorbs the unroll's observations
(after the update, so behaviour and learner log-probs use the same statistics).
A warm start (`init_from`, `train.warm_start`) begins with a snapshot's actor and normaliser, optionally
with `critic_warmup_updates` updates in which the actor's gradients are zero (so Adam leaves it as loaded).
The cost limit follows `cost_limit_schedule` from `cost_limit_start` to `cost_limit_end` over the window
[schedule_start, schedule_end] (fractions of num_updates), e.g. DSRL's 150 -> 5 over epochs 200-1800 of 2000.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import pathlib
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.envs.base import Env, State, Wrapper
from brax.envs.wrappers import training as brax_training
from flax import struct

from copdt_jax.checkpoint import Checkpointer, CheckpointError
from eval.report import atomic_write

from train import networks as nets
from train.lagrangian import PIDState, cost_limit_schedule, pid_init, pid_update
from train.ppo_config import (LAGRANGIAN_SIGNALS, PPOLagConfig, changed_env_options, config_from_args,
                              make_arg_parser, policy_env, resolve_task, saute_budgets, target_speeds, task_config,
                              task_spec_or_exit)
from train.ppo_losses import PPOBatch, compute_gae, ppo_lagrangian_loss
from train.pipeline import check_run_dir
from train.snapshots import list_snapshots, save_snapshot
from train.warm_start import load_warm_start


class NextObsWrapper(Wrapper):
    """Keeps the true next observation in `info["next_obs"]`; AutoResetWrapper overwrites `obs` only."""

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        state.info["next_obs"] = state.obs
        return state

    def step(self, state: State, action: jax.Array) -> State:
        state = self.env.step(state, action)
        state.info["next_obs"] = state.obs
        return state


@struct.dataclass
class EpisodeAcc:
    """Running per-env episode sums [B]; `valid` is 0 until the env's first (possibly staggered) episode ends."""

    ret: jax.Array
    cost: jax.Array
    valid: jax.Array


@struct.dataclass
class TrainState:
    params: Any
    opt_state: Any
    norm: nets.Normaliser
    pid: PIDState
    env_state: State
    episodes: EpisodeAcc
    key: jax.Array
    update: jax.Array  # int32, updates done


@struct.dataclass
class Transition:
    obs: jax.Array
    next_obs: jax.Array
    action: jax.Array
    logp: jax.Array
    reward: jax.Array
    cost: jax.Array
    termination: jax.Array
    budget_left: jax.Array  # after the step (Sauté agents; 0 otherwise)
    speed_excess: jax.Array  # max(0, velocity - target speed) of the step (speed-commanded agents; 0 otherwise)
    done: jax.Array
    ep_done: jax.Array  # episode finished and counted (valid)
    ep_ret: jax.Array
    ep_cost: jax.Array


@struct.dataclass
class Trainer:
    """Pure pieces of one training run: init(key) -> TrainState, chunk(TrainState) -> (TrainState,
    (metrics [S], snapshot)), train(key) -> (TrainState, metrics [C, S], snapshots [C])."""

    init: Any = struct.field(pytree_node=False)
    chunk: Any = struct.field(pytree_node=False)
    train: Any = struct.field(pytree_node=False)
    snapshot: Any = struct.field(pytree_node=False)  # (TrainState, metrics [S] | None) -> snapshot pytree
    networks: nets.Networks = struct.field(pytree_node=False)


def _make_optimizer(config: PPOLagConfig) -> optax.GradientTransformation:
    # Each network clips its own gradient norm, so large value-loss gradients never starve the actor.
    def one():
        return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.learning_rate))

    labels = lambda p: {k: jax.tree.map(lambda _: k, v) for k, v in p.items()}
    return optax.multi_transform({"actor": one(), "critic_r": one(), "critic_c": one()}, labels)


def make_trainer(env: Env, config: PPOLagConfig) -> Trainer:
    """Builds init / chunk / train for an unbatched Brax env whose step cost is `state.info["cost"]`."""
    if config.num_updates % config.snapshot_every:
        raise ValueError(f"num_updates ({config.num_updates}) must be a multiple of snapshot_every "
                         f"({config.snapshot_every})")
    batch_size = config.num_envs * config.unroll_length
    if batch_size % config.num_minibatches:
        raise ValueError(f"num_envs * unroll_length ({batch_size}) must divide into {config.num_minibatches} minibatches")
    if config.lagrangian_signal not in LAGRANGIAN_SIGNALS:
        raise ValueError(f"lagrangian_signal must be one of {LAGRANGIAN_SIGNALS}, got {config.lagrangian_signal!r}")
    saute = saute_budgets(config) is not None
    commanded = target_speeds(config) is not None
    env = policy_env(env, config)
    wenv = brax_training.wrap(NextObsWrapper(env), episode_length=config.episode_length)
    obs_size, act_size = int(env.observation_size), int(env.action_size)
    networks = nets.make_networks(obs_size, act_size, config.hidden_sizes, config.activation, config.init_log_std)
    tx = _make_optimizer(config)
    start_update = int(round(config.schedule_start * config.num_updates))
    end_update = int(round(config.schedule_end * config.num_updates))
    limit_at = functools.partial(cost_limit_schedule, start=config.cost_limit_start, end=config.cost_limit_end,
                                 start_update=start_update, end_update=end_update)
    loss_fn = functools.partial(ppo_lagrangian_loss, networks=networks, clip_eps=config.clip_eps,
                                vf_coef=config.vf_coef, ent_coef=config.ent_coef,
                                normalize_advantages=config.normalize_advantages, rescale=config.rescale)
    norm_of = lambda ts, x: nets.normalise(ts.norm, x, config.obs_clip)

    # A warm start (config.init_from) replaces the fresh actor and normaliser; critics and Adam start fresh.
    warm = load_warm_start(config.init_from, obs_size, act_size, config) if config.init_from else None

    def init(key: jax.Array) -> TrainState:
        key_params, key_env, key_stagger, key = jax.random.split(key, 4)
        params = networks.init(key_params)
        norm = nets.normaliser_init(obs_size)
        if warm is not None:
            params = {**params, "actor": jax.tree.map(jnp.asarray, warm[0])}
            norm = jax.tree.map(jnp.asarray, warm[1])
        env_state = wenv.reset(jax.random.split(key_env, config.num_envs))
        if config.stagger_resets:  # spread episode ends so every update sees some finished episodes
            steps = jax.random.randint(key_stagger, (config.num_envs,), 0, config.episode_length)
            env_state.info["steps"] = steps.astype(env_state.info["steps"].dtype)
        zeros = jnp.zeros((config.num_envs,), jnp.float32)
        valid = zeros if config.stagger_resets else jnp.ones_like(zeros)
        return TrainState(params=params, opt_state=tx.init(params), norm=norm,
                          pid=pid_init(config.lagrangian_init, config.pid_ki), env_state=env_state,
                          episodes=EpisodeAcc(zeros, zeros, valid), key=key, update=jnp.zeros((), jnp.int32))

    def env_step(ts: TrainState, carry, unused_t):
        env_state, acc, key = carry
        key, key_act = jax.random.split(key)
        mean, log_std = networks.actor(ts.params["actor"], norm_of(ts, env_state.obs))
        raw = mean + jnp.exp(log_std) * jax.random.normal(key_act, mean.shape)
        logp = nets.gaussian_log_prob(raw, mean, log_std)
        nstate = wenv.step(env_state, jnp.clip(raw, -1.0, 1.0))
        reward = nstate.reward.astype(jnp.float32)
        cost = nstate.info["cost"].astype(jnp.float32)
        done = nstate.done.astype(jnp.float32)
        termination = done * (1.0 - nstate.info["truncation"].astype(jnp.float32))
        ret, ep_cost = acc.ret + reward, acc.cost + cost
        counted = done * acc.valid
        left = nstate.info["budget_left"] if saute else jnp.zeros_like(reward)
        excess = nstate.info["speed_excess"] if commanded else jnp.zeros_like(reward)
        tr = Transition(obs=env_state.obs, next_obs=nstate.info["next_obs"], action=raw, logp=logp,
                        reward=reward, cost=cost, termination=termination, budget_left=left,
                        speed_excess=excess, done=done,
                        ep_done=counted,
                        ep_ret=counted * ret, ep_cost=counted * ep_cost)
        acc = EpisodeAcc(ret * (1.0 - done), ep_cost * (1.0 - done), jnp.maximum(acc.valid, done))
        return (nstate, acc, key), tr

    def sgd_step(ts_fixed, carry, mb: PPOBatch):
        params, opt_state = carry
        (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, mb, ts_fixed.pid.lagrangian)
        if config.critic_warmup_updates:  # zero actor gradients keep Adam's moments, and so the actor, at rest
            still = (ts_fixed.update < config.critic_warmup_updates).astype(jnp.float32)
            grads = {**grads, "actor": jax.tree.map(lambda g: g * (1.0 - still), grads["actor"])}
        updates, opt_state = tx.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), metrics

    def update_step(ts: TrainState, unused_t):
        key_roll, key_sgd, key = jax.random.split(ts.key, 3)
        (env_state, acc, _), traj = jax.lax.scan(functools.partial(env_step, ts),
                                                 (ts.env_state, ts.episodes, key_roll), None,
                                                 length=config.unroll_length)
        nobs, nnext = norm_of(ts, traj.obs), norm_of(ts, traj.next_obs)
        crit = lambda name, x: networks.critic(ts.params[name], x)
        reward = jnp.where(traj.budget_left < 0, -config.saute_penalty, traj.reward) if saute else traj.reward
        if commanded:
            reward = reward - config.target_speed_penalty * traj.speed_excess
        critic_reward = (reward - config.termination_penalty * traj.termination) * config.reward_scale
        adv_r, tgt_r = compute_gae(critic_reward, crit("critic_r", nobs),
                                   crit("critic_r", nnext), traj.termination, traj.done, config.gamma,
                                   config.gae_lambda)
        adv_c, tgt_c = compute_gae(traj.cost * config.cost_scale, crit("critic_c", nobs), crit("critic_c", nnext),
                                   traj.termination, traj.done, config.cost_gamma, config.gae_lambda)
        n_eps = traj.ep_done.sum()
        ep_ret = traj.ep_ret.sum() / jnp.maximum(n_eps, 1.0)
        ep_cost = traj.ep_cost.sum() / jnp.maximum(n_eps, 1.0)
        cost_limit = limit_at(ts.update)
        cost_per_step = traj.cost.mean()
        if config.lagrangian_signal == "rate":  # every step's cost, scaled to an episode (PPOLagConfig doc)
            signal, measured = cost_per_step * config.episode_length, jnp.bool_(True)
        else:  # the episodes that finished in this update, if any
            signal, measured = ep_cost, n_eps > 0
        pid = pid_update(ts.pid, signal, cost_limit, kp=config.pid_kp, ki=config.pid_ki, kd=config.pid_kd,
                         p_smoothing=config.pid_p_smoothing, d_smoothing=config.pid_d_smoothing,
                         lagrangian_max=config.lagrangian_max, active=measured & (not saute) & (not commanded))
        ts = ts.replace(pid=pid)
        flat = lambda x: x.reshape((batch_size,) + x.shape[2:])
        data = PPOBatch(nobs=flat(nobs), actions=flat(traj.action), logp=flat(traj.logp), adv_r=flat(adv_r),
                        adv_c=flat(adv_c), target_r=flat(tgt_r), target_c=flat(tgt_c))

        def epoch(carry, key_epoch):
            perm = jax.random.permutation(key_epoch, batch_size)
            mbs = jax.tree.map(lambda x: x[perm].reshape((config.num_minibatches, -1) + x.shape[1:]), data)
            return jax.lax.scan(functools.partial(sgd_step, ts), carry, mbs)

        (params, opt_state), sgd_metrics = jax.lax.scan(
            epoch, (ts.params, ts.opt_state), jax.random.split(key_sgd, config.update_epochs))
        norm = nets.normaliser_update(ts.norm, traj.obs) if config.normalize_obs else ts.norm
        metrics = {k: v.mean() for k, v in sgd_metrics.items()}
        metrics.update({"episode/count": n_eps, "episode/reward": ep_ret, "episode/cost": ep_cost,
                        "lagrangian/lambda": pid.lagrangian, "lagrangian/cost_limit": cost_limit,
                        "lagrangian/cost_signal": signal,
                        "rollout/reward_per_step": traj.reward.mean(), "rollout/cost_per_step": cost_per_step})
        if commanded:
            metrics["rollout/speed_excess_per_step"] = traj.speed_excess.mean()
        ts = ts.replace(params=params, opt_state=opt_state, norm=norm, env_state=env_state, episodes=acc,
                        key=key, update=ts.update + 1)
        return ts, metrics

    def snapshot(ts: TrainState, metrics=None) -> dict:
        """Acting policy + statistics; episode means are over the episodes finished in `metrics`' updates."""
        if metrics is None:
            n = r = c = jnp.zeros((), jnp.float32)
        else:
            counts = metrics["episode/count"]
            n = counts.sum()
            r = (metrics["episode/reward"] * counts).sum() / jnp.maximum(n, 1.0)
            c = (metrics["episode/cost"] * counts).sum() / jnp.maximum(n, 1.0)
        return {"arrays": {"actor": ts.params["actor"],
                           "obs_norm": {"mean": ts.norm.mean, "var": ts.norm.var, "count": ts.norm.count}},
                "stats": {"update": ts.update, "cost_limit": limit_at(ts.update), "lagrangian": ts.pid.lagrangian,
                          "episode_count": n, "episode_reward": r, "episode_cost": c}}

    def chunk(ts: TrainState):
        ts, metrics = jax.lax.scan(update_step, ts, None, length=config.snapshot_every)
        return ts, (metrics, snapshot(ts, metrics))

    def train(key: jax.Array):
        ts = init(key)
        ts, (metrics, snaps) = jax.lax.scan(lambda t, _: chunk(t), ts, None,
                                            length=config.num_updates // config.snapshot_every)
        return ts, metrics, snaps

    return Trainer(init=init, chunk=chunk, train=train, snapshot=snapshot, networks=networks)


def make_train(env: Env, config: PPOLagConfig):
    """`train(key) -> (TrainState, metrics {name: [C, S]}, snapshots [C])`, pure and jittable."""
    return make_trainer(env, config).train


def snapshot_meta(task_name: str, env: Env, config: PPOLagConfig, seed: int, stats: dict) -> dict:
    """JSON sidecar of a snapshot: what rebuilds the policy plus the training statistics of that moment."""
    update = int(stats["update"])
    return {"task": task_name, "seed": int(seed), "update": update,
            "env_steps": update * config.num_envs * config.unroll_length,
            "observation_size": int(policy_env(env, config).observation_size), "action_size": int(env.action_size),
            "hidden_sizes": list(config.hidden_sizes), "activation": config.activation, "obs_clip": config.obs_clip,
            "episode_length": config.episode_length,
            **{k: float(v) for k, v in stats.items() if k != "update"},
            "config": dataclasses.asdict(config)}


def _resume_state(out: pathlib.Path, ck: Checkpointer, run: dict, ts: TrainState) -> TrainState:
    """The checkpointed TrainState of the run in `out` (CheckpointError if it belongs to another run)."""
    saved_run = json.loads((out / "config.json").read_text()) if (out / "config.json").exists() else None
    run = json.loads(json.dumps(run))  # tuples -> lists, as stored
    if saved_run is not None and "config" in saved_run:  # a field added since then has its (then implicit) default
        defaults = json.loads(json.dumps(dataclasses.asdict(PPOLagConfig())))
        saved_run["config"] = {**defaults, **saved_run["config"]}
    if saved_run is not None and saved_run != run:
        keys = sorted(k for k in set(saved_run) | set(run) if saved_run.get(k) != run.get(k))
        saved_cfg = saved_run.get("config", {})
        fields = [f for f in sorted(set(saved_cfg) | set(run["config"])) if saved_cfg.get(f) != run["config"].get(f)]
        raise CheckpointError(f"{out / 'config.json'} was written for another run: {', '.join(keys)} differ"
                              + (f" (config fields {', '.join(fields)})" if fields else "")
                              + "; resume with the same task, seed, task options and hyperparameters")
    ts, _ = ck.restore(ts)
    return ts


def _kept_metrics(out: pathlib.Path, update: int) -> list[dict]:
    """metrics.jsonl rows up to `update` (a resumed run drops the rows of chunks it will redo)."""
    path = out / "metrics.jsonl"
    if not path.exists():
        return []
    return [row for row in map(json.loads, path.read_text().splitlines()) if row["update"] <= update]


def train_behaviour(task, out_dir, config: PPOLagConfig | None = None, seed: int = 0, verbose: bool = True, *,
                    resume: bool = False, until_update: int | None = None, time_limit_s: float | None = None):
    """Trains one behaviour agent and writes its snapshots (update 0 and every `snapshot_every` updates).

    Args:
      task: registered task name (or a `TaskSpec`, e.g. `envs.with_options(spec, **envs.CPU_SAFE_SOLVER)`).
      out_dir: directory for snapshot_<update>.npz/.json, config.json (with the task options that differ from
        the defaults), metrics.jsonl and checkpoint/ (the full training state after the last chunk: networks,
        optimiser, normaliser, multiplier, envs and key; orbax, replaced atomically). It must be empty or
        absent unless `resume`.
      config: hyperparameters (default: `task_config(task)`); episode_length is taken from the task.
        `config.init_from` warm-starts the actor and normaliser from a snapshot (`train.warm_start`); a resumed
        run takes them from its checkpoint instead.
      seed: PRNG seed; the run is a deterministic function of (task, config, seed) on one device.
      resume: continue the run in `out_dir` from its checkpoint (CheckpointError if that run had another task,
        seed, task options or config); a resumed run writes the same snapshots as one that never stopped.
      until_update: stop (with a checkpoint) once this many updates are done; resume later.
      time_limit_s: stop (with a checkpoint) after the first chunk that ends past this many seconds.
    Returns:
      (make_policy, params, metrics): `make_policy = make_inference_fn(networks)`, params the last snapshot's
      arrays ({"actor", "obs_norm"}), metrics a list of per-chunk dicts (means over the chunk).
    """
    spec, env = resolve_task(task)
    config = dataclasses.replace(config or task_config(spec), episode_length=spec.episode_length)
    out = pathlib.Path(out_dir)
    check_run_dir(out, resume)
    out.mkdir(parents=True, exist_ok=True)
    run = {"task": spec.name, "seed": seed, "env_options": changed_env_options(spec),
           "config": dataclasses.asdict(config)}
    trainer = make_trainer(env, config)
    ts = jax.jit(trainer.init)(jax.random.PRNGKey(seed))
    ck = Checkpointer(out / "checkpoint", max_to_keep=1)
    history = []
    if resume and ck.latest_step() is not None:
        ts = _resume_state(out, ck, run, ts)
        history = _kept_metrics(out, int(ts.update))
        if verbose:
            print(f"[{spec.name}] resuming {out} at update {int(ts.update)}", flush=True)
    elif resume and len(list_snapshots(out)) > 1:  # snapshots past update 0
        raise CheckpointError(f"{out} holds snapshots past update 0 but no checkpoint/ to resume from "
                              "(a run from before checkpoints were kept?); train into another directory")
    atomic_write(str(out / "config.json"), json.dumps(run, indent=1) + "\n")
    snap = jax.device_get(jax.jit(trainer.snapshot)(ts))
    if int(ts.update) == 0:
        save_snapshot(out, snap["arrays"], snapshot_meta(spec.name, env, config, seed, snap["stats"]))
    chunk = jax.jit(trainer.chunk, donate_argnums=0)
    steps_per_chunk = config.snapshot_every * config.num_envs * config.unroll_length
    last = config.num_updates if until_update is None else min(int(until_update), config.num_updates)
    t_start = time.perf_counter()
    # the kept rows replace the file atomically; each chunk's row is then appended as it finishes
    atomic_write(str(out / "metrics.jsonl"), "".join(json.dumps(row) + "\n" for row in history))
    with open(out / "metrics.jsonl", "a") as log:
        for c in range(int(ts.update) // config.snapshot_every, last // config.snapshot_every):
            t0 = time.perf_counter()
            ts, (metrics, snap) = chunk(ts)
            metrics, snap = jax.device_get((metrics, snap))
            dt = time.perf_counter() - t0
            save_snapshot(out, snap["arrays"], snapshot_meta(spec.name, env, config, seed, snap["stats"]))
            row = {"update": int(snap["stats"]["update"]), "seconds": dt, "steps_per_second": steps_per_chunk / dt,
                   **{k: float(np.mean(v)) for k, v in metrics.items()},
                   **{f"chunk/{k}": float(v) for k, v in snap["stats"].items() if k != "update"}}
            history.append(row)
            log.write(json.dumps(row) + "\n")
            log.flush()
            ck.save(row["update"], ts, run)  # after the row: a resumed run redoes any chunk it lacks
            if verbose:
                print(f"[{spec.name}] update {row['update']}/{config.num_updates} "
                      f"steps {row['update'] * config.num_envs * config.unroll_length} "
                      f"sps {row['steps_per_second']:.0f} ep_reward {row['chunk/episode_reward']:.1f} "
                      f"ep_cost {row['chunk/episode_cost']:.1f} (n={row['chunk/episode_count']:.0f}) "
                      f"limit {row['chunk/cost_limit']:.1f} lambda {row['chunk/lagrangian']:.3f}", flush=True)
            if time_limit_s is not None and time.perf_counter() - t_start >= time_limit_s:
                if verbose:
                    print(f"[{spec.name}] time limit {time_limit_s:g} s reached at update {row['update']}; "
                          f"continue with --resume", flush=True)
                break
    ck.close()
    return nets.make_inference_fn(trainer.networks, config.obs_clip), snap["arrays"], history


def main(argv=None) -> int:
    """CLI: `python -m train.ppo_lagrangian --task HopperVelocityV1 --out-dir runs/behaviour/hopper`."""
    parser = make_arg_parser()
    args = parser.parse_args(argv)
    spec = task_spec_or_exit(parser, args.task, args.env_options)
    config = config_from_args(args, task_config(spec, args.preset))
    try:
        train_behaviour(spec, args.out_dir, config, seed=args.seed, resume=args.resume,
                        until_update=args.until_update, time_limit_s=args.time_limit)
    except (FileExistsError, CheckpointError) as e:
        parser.error(str(e))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
