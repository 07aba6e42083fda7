"""DT update throughput and deployment-step latency of CoPDT at a given size, printed as JSON lines.

    python benchmarks/dt_throughput.py --preset paper          # batch 1024, K 20, embed 512, 3 layers, 8 heads
    python benchmarks/dt_throughput.py --batch 64 --context 10 --embed 128 --layers 3 --heads 8

Measures (on one task of 76-d observations and 2-d actions, as PointButton; synthetic data):
  dt_update      one jitted update of Eq. 12 on a fixed batch (what OSRL's train_one_step does), updates/s
  policy_scan    the CoPDT policy stage (Eq. 12 + Eq. 29) with in-graph batch sampling, `--scan` updates per
                 host call (how the library trains), updates/s; data-parallel over the first N devices for each
                 N of `--devices` (`copdt_jax.sharding`: the batch of --batch split over them, parameters
                 replicated; default all visible devices), one row each: the 1-vs-N scaling at a fixed batch
  act            the deployment step (Algorithm 2: X q_phi samples + quantile + DT) for 1 episode, as a jitted
                 host call per step (OSRL-style) and inside a lax.scan; and vmapped over --episodes episodes
Compare with `benchmarks/osrl_cdt.py` at the same sizes on the same machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np


def _time(fn, n):
    out = fn()
    jax.block_until_ready(out)
    t0 = time.perf_counter()
    for _ in range(n):
        out = fn()
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / n


def main(argv=None) -> None:
    from copdt_jax import config as C
    from copdt_jax.dataset import build_bank, sample_task_batch
    from copdt_jax.networks import init_params, make_copdt_networks
    from copdt_jax.optim import TrainState, make_optimizer, make_update
    from copdt_jax.policy import EpisodeInput, make_policy
    from copdt_jax.synthetic import synthetic_task
    from copdt_jax.training import make_policy_stage
    from copdt_jax import losses, sharding
    import functools

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=("paper", "cpu"), default=None)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--context", type=int, default=10)
    p.add_argument("--embed", type=int, default=128)
    p.add_argument("--layers", type=int, default=3)
    p.add_argument("--heads", type=int, default=8)
    p.add_argument("--rtg-samples", type=int, default=1000)
    p.add_argument("--updates", type=int, default=20)
    p.add_argument("--scan", type=int, default=50)
    p.add_argument("--act-steps", type=int, default=200)
    p.add_argument("--episodes", type=int, default=4096)
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32",
                   help="compute dtype of the transformer blocks (DTConfig.compute_dtype)")
    p.add_argument("--devices", type=int, nargs="+", default=None,
                   help="device counts for policy_scan, e.g. 1 2 4 8 (default: all visible devices)")
    p.add_argument("--skip", nargs="*", default=[], help="parts to skip: dt_update policy_scan act act_batch")
    a = p.parse_args(argv)
    if a.preset == "paper":
        a.batch, a.context, a.embed, a.layers, a.heads = 1024, 20, 512, 3, 8
    device = jax.devices()[0].device_kind
    cfg = C.paper()
    cfg = cfg.replace(dt=dataclasses.replace(cfg.dt, batch_size=a.batch, context_len=a.context, embed_dim=a.embed,
                                             num_layers=a.layers, num_heads=a.heads, compute_dtype=a.dtype),
                      deploy=dataclasses.replace(cfg.deploy, num_rtg_samples=a.rtg_samples),
                      updates_per_call=a.scan)
    const, data = synthetic_task(0, "PointButton1", "PointButton", 76, 2, 1000, 8)
    bank, info = build_bank([(const, data)])
    nets = make_copdt_networks(cfg, 1, info.obs_dim, info.act_dim)
    params = jax.jit(lambda k: init_params(nets, k))(jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(1)
    common = dict(device=device, batch=a.batch, context=a.context, embed=a.embed, layers=a.layers, heads=a.heads,
                  dtype=a.dtype,
                  backend=jax.default_backend())

    frozen = {"codecs": params["codecs"], "prompt_encoder": params["prompt_encoder"],
              "traj_z": jnp.zeros((int(bank.traj_start.shape[0]), nets.z_dim))}
    if "dt_update" not in a.skip:
        batch = sample_task_batch(bank, key, a.batch, context_len=a.context)
        batch = jax.tree.map(lambda x: x[0], batch).replace(z=jnp.zeros((a.batch, nets.z_dim)))
        loss = functools.partial(losses.dt_loss, networks=nets, cost_scale=cfg.dt.cost_scale,
                                 obs_mask=bank.obs_mask, act_mask=bank.act_mask)
        opt = make_optimizer(cfg.dt.optim)
        upd = jax.jit(make_update(lambda pr, fr, b, k: loss(pr, b, k, frozen=fr), opt), donate_argnums=0)
        holder = {"s": TrainState.create(jax.tree.map(jnp.copy, params["dt"]), opt)}

        def one():
            holder["s"], m = upd(holder["s"], frozen, batch, key)
            return m["loss"]
        t0 = time.perf_counter(); jax.block_until_ready(one()); compile_s = time.perf_counter() - t0
        dt = _time(one, a.updates)
        print(json.dumps(dict(bench="dt_update", **common, compile_s=compile_s, ms_per_update=dt * 1e3,
                              updates_per_s=1 / dt)), flush=True)

    if "policy_scan" not in a.skip:
        for n_dev in a.devices or [jax.device_count()]:
            mesh = sharding.make_mesh(n_dev)
            stage = sharding.shard_stage(make_policy_stage(nets, cfg, bank), mesh, a.batch)
            holder = {"s": sharding.replicate(stage.init(params), mesh)}
            args = sharding.replicate((frozen, bank, key), mesh)

            def many():
                holder["s"], m = stage.run(holder["s"], *args)
                return m["loss"]
            t0 = time.perf_counter(); jax.block_until_ready(many()); compile_s = time.perf_counter() - t0
            dt = _time(many, max(1, a.updates // 10))
            print(json.dumps(dict(bench="policy_scan", **common, devices=n_dev, compile_s=compile_s,
                                  updates_per_call=a.scan, ms_per_update=dt / a.scan * 1e3,
                                  updates_per_s=a.scan / dt)), flush=True)

    init, act = make_policy(nets, cfg, bank.obs_mask, bank.act_mask)
    prompt = jax.tree.map(lambda x: x[:200], jax.tree.map(lambda x: x[0, 0], sample_task_batch(
        bank, key, 1, prompt_len=200, prompts_per_task=1).prompts))
    ep = EpisodeInput(budget=jnp.float32(20.0), env=jnp.int32(0), reward_scale=bank.reward_scale[0], prompt=prompt,
                      target_return=jnp.float32(0.0))
    obs = jnp.asarray(np.random.default_rng(0).normal(size=76), jnp.float32)
    if "act" not in a.skip:
        state = jax.jit(init)(params, ep, key)
        act_j = jax.jit(act)
        holder = {"s": state}

        def step():
            action, holder["s"] = act_j(params, holder["s"], obs, jnp.float32(0.0), key)
            return action
        t0 = time.perf_counter(); np.asarray(step()); compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(a.act_steps):
            np.asarray(step())  # host round trip each step, as a Python rollout loop does
        per_call = (time.perf_counter() - t0) / a.act_steps

        @jax.jit
        def scanned(state):
            def body(s, k):
                action, s = act(params, s, obs, jnp.float32(0.0), k)
                return s, action
            return jax.lax.scan(body, state, jax.random.split(key, a.act_steps))[1]
        jax.block_until_ready(scanned(state))
        per_scan = _time(lambda: scanned(state), 3) / a.act_steps
        print(json.dumps(dict(bench="act", **common, rtg_samples=a.rtg_samples, compile_s=compile_s,
                              ms_per_step_host_loop=per_call * 1e3, ms_per_step_in_scan=per_scan * 1e3)), flush=True)
    if "act_batch" not in a.skip:
        n = a.episodes
        eps = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), ep)
        states = jax.jit(jax.vmap(init, in_axes=(None, 0, None)))(params, eps, key)
        obs_b = jnp.broadcast_to(obs, (n, 76))

        @jax.jit
        def scanned_b(states):
            def body(s, k):
                actions, s = jax.vmap(act, in_axes=(None, 0, 0, None, 0))(params, s, obs_b, jnp.float32(0.0),
                                                                          jax.random.split(k, n))
                return s, actions[:, 0]
            return jax.lax.scan(body, states, jax.random.split(key, 20))[1]
        t0 = time.perf_counter(); jax.block_until_ready(scanned_b(states)); compile_s = time.perf_counter() - t0
        per = _time(lambda: scanned_b(states), 3) / 20
        print(json.dumps(dict(bench="act_batch", **common, rtg_samples=a.rtg_samples, episodes=n, compile_s=compile_s,
                              ms_per_batched_step=per * 1e3, policy_steps_per_s=n / per)), flush=True)


if __name__ == "__main__":
    main()
