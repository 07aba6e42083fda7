"""Evaluation throughput: CoPDT deployment step + MJX task step for many parallel episodes, as JSON.

    python benchmarks/eval_throughput.py --task HopperVelocityV1 --episodes 4096 --steps 100 --preset paper

Builds an (untrained) CoPDT model of the chosen preset on the task's sizes (speed does not depend on the
weights), then times the jitted batched rollout of `eval.rollout` (X = --rtg-samples q_phi samples and
their beta_t-quantile per step per episode, K-step DT) and reports policy-and-environment steps/s and the
per-step time of one batched step. The paper's figure: 0.017 s per step for one episode (RTX 4090).
`--devices 1 2 4 8` repeats each measurement with the episodes split over the first N devices
(`eval.rollout`'s mesh; default all visible devices): the 1-vs-N scaling of evaluation.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np


def main(argv=None) -> None:
    import envs
    from copdt_jax import config as C, sharding
    from copdt_jax.dataset import build_bank
    from copdt_jax.networks import init_params, make_copdt_networks
    from copdt_jax.synthetic import synthetic_task
    from eval.evaluator import EvalOptions, evaluate
    from train.pipeline import Model, save_model, load_model

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="HopperVelocityV1")
    p.add_argument("--preset", choices=("paper", "quick"), default="paper")
    p.add_argument("--episodes", type=int, nargs="+", default=[4096])
    p.add_argument("--steps", type=int, default=100, help="episode length cap for the timing")
    p.add_argument("--rtg-samples", type=int, default=1000)
    p.add_argument("--devices", type=int, nargs="+", default=None,
                   help="device counts to split the episodes over, e.g. 1 2 4 8 (default: all visible devices)")
    a = p.parse_args(argv)
    spec = envs.spec(a.task)
    cfg = C.PRESETS[a.preset]()
    cfg = cfg.replace(deploy=dataclasses.replace(cfg.deploy, num_rtg_samples=a.rtg_samples))
    const, data = synthetic_task(0, spec.name, spec.env_group, spec.observation_size, spec.action_size,
                                 spec.episode_length, 4)
    bank, info = build_bank([(const, data)])
    nets = make_copdt_networks(cfg, 1, info.obs_dim, info.act_dim)
    params = jax.jit(lambda k: init_params(nets, k))(jax.random.PRNGKey(0))
    import tempfile
    d = tempfile.mkdtemp()
    model = load_model(save_model(f"{d}/model", cfg, nets, params, bank, info))
    for n_dev in a.devices or [jax.device_count()]:
        mesh = sharding.make_mesh(n_dev)
        for n in a.episodes:
            opts = EvalOptions(budgets=(20.0,), episodes=n, seeds=(0,), max_parallel=n, episode_length=a.steps)
            t0 = time.perf_counter()
            evaluate(model, opts, report_fn=lambda s: None, mesh=mesh)  # compile + first run
            first = time.perf_counter() - t0
            t0 = time.perf_counter()
            evaluate(model, opts, report_fn=lambda s: None, mesh=mesh)
            dt = time.perf_counter() - t0
            print(json.dumps(dict(bench="eval_throughput", device=jax.devices()[0].device_kind, devices=n_dev,
                                  task=spec.name, preset=a.preset, context=cfg.dt.context_len,
                                  embed=cfg.dt.embed_dim, rtg_samples=a.rtg_samples, episodes=n, steps=a.steps,
                                  first_call_s=first, run_s=dt, steps_per_s=n * a.steps / dt,
                                  s_per_batched_step=dt / a.steps)), flush=True)


if __name__ == "__main__":
    main()
