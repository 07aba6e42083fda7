"""Few-shot transfer of a trained CoPDT model to a new task of one of its environments (paper Sec. 5.3,
Fig. 4 (b)-(c), App. F.7, F.12): full fine-tuning (FFT), LoRA, or training from scratch on the same data.

    finetune_copdt("runs/pre/model", "data/HopperVelocityV2.hdf5", "runs/ft-lora", method="lora")

The transfer data is the paper's: the `experts` trajectories of highest reward return with cost return
<= `expert_budget` (10 and 10) of the given dataset, written to <out>/transfer_data/ so the run is
reproducible; the task keeps the full dataset's constants (Rmax, Rmin, max cost) for normalised reports.

* "fft": the policy stage (Eq. 12 DT + Eq. 29 CPRTG) continues from the pretrained DT and q_phi on the new
  task; the codecs and the prompt encoder stay as pretrained (the new task's z is p_e of its data).
* "lora": the same stage with the DT's transformer and q_phi's MLP frozen and LoRA adapters (rank r,
  alpha = 2r by default, `copdt_jax.lora`) trained instead; the written model has them merged.
* "scratch": all of Algorithm 1 on the transfer data alone with the model's configuration (no pretraining),
  the paper's baseline.

The task's environment must be one of the model's (its codecs and input/output heads are reused); a new
environment needs new heads, i.e. a model trained with that environment (`copdt train`). The result,
<out>/model, is an ordinary model of the one new task: `copdt eval <out>/model` evaluates it.
<out>/finetune.json records the method, the base model, the trajectories used and the trainable counts.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import time
from typing import Callable

import jax
import numpy as np

from copdt_jax import config as config_lib
from copdt_jax import dsrl_io, lora, sharding
from copdt_jax.checkpoint import Checkpointer
from copdt_jax.dataset import build_bank
from copdt_jax.training import adapt_stage, encode_trajectories, frozen_inputs, make_policy_stage
from eval.report import atomic_write
from train.pipeline import _bank_meta, _Logger, _run_stage, check_run_dir, load_model, save_model, train_copdt

METHODS = ("fft", "lora", "scratch")


def transfer_config(cfg: config_lib.CoPDTConfig, *, steps: int | None = None, learning_rate: float | None = None,
                    seed: int | None = None) -> config_lib.CoPDTConfig:
    """The model's configuration with the fine-tuning run's policy updates, learning rate and seed."""
    r = dataclasses.replace
    dt = cfg.dt
    if steps is not None:
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        dt = r(dt, steps=int(steps))
    if learning_rate is not None:
        if not learning_rate > 0:
            raise ValueError(f"learning_rate must be > 0, got {learning_rate}")
        dt = r(dt, optim=r(dt.optim, learning_rate=float(learning_rate)))
    return cfg.replace(dt=dt, **({} if seed is None else {"seed": int(seed)}))


def finetune_copdt(model_dir: str | os.PathLike, dataset: str | os.PathLike, out_dir: str | os.PathLike, *,
                   method: str = "lora", lora_cfg: lora.LoRAConfig | None = None, steps: int | None = None,
                   learning_rate: float | None = None, experts: int | None = 10, expert_budget: float = 10.0,
                   seed: int | None = None, resume: bool = False, checkpoint_every: int = 10,
                   report: Callable[[str], None] = print, progress: bool = True, mesh=None) -> pathlib.Path:
    """Adapts the model in `model_dir` to the task of `dataset` (module doc); returns <out_dir>/model.

    experts=None trains on the whole dataset. steps / learning_rate: the policy stage's (default: the
    model's). Nothing in `out_dir` is touched unless it is empty or resume=True.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    lora_cfg = lora_cfg or lora.LoRAConfig()
    out = pathlib.Path(out_dir)
    check_run_dir(out, resume)
    mesh = sharding.make_mesh() if mesh is None else mesh
    model = load_model(model_dir, mesh)
    data, const = dsrl_io.read_dataset(dataset)
    if const.env_group not in model.env_names:
        raise ValueError(f"{dataset}: task {const.task} is in environment {const.env_group!r}, for which the model "
                         f"{model_dir} has no codecs or heads (its environments: {list(model.env_names)}); "
                         "fine-tuning adapts a model to new tasks of its own environments")
    if experts is None:
        subset, ids = data, np.arange(len(dsrl_io.trajectory_bounds(data)[0]))
    else:
        subset, ids = dsrl_io.expert_subset(data, experts, expert_budget, source=str(dataset))
    cfg = transfer_config(model.config, steps=steps, learning_rate=learning_rate, seed=seed)
    rewards, costs = dsrl_io.episode_returns(subset)
    record = {"method": method, "base_model": str(pathlib.Path(model_dir).resolve()), "dataset": str(dataset),
              "task": const.task, "trajectories": ids.tolist(), "reward_returns": rewards.tolist(),
              "cost_returns": costs.tolist(), "experts": experts, "expert_budget": expert_budget,
              "policy_steps": cfg.dt.steps, "learning_rate": cfg.dt.optim.learning_rate}
    if method == "lora":
        record["lora"] = dataclasses.asdict(lora_cfg)

    out.mkdir(parents=True, exist_ok=True)
    data_path = out / "transfer_data" / pathlib.Path(dataset).name
    if not data_path.exists():
        dsrl_io.write_dataset(data_path, subset, const)
    report(f"transfer data: {len(ids)} trajectories of {const.task} (reward {rewards.min():.1f}..{rewards.max():.1f}, "
           f"cost {costs.min():.0f}..{costs.max():.0f}) -> {data_path}")
    t0 = time.perf_counter()
    if method == "scratch":
        atomic_write(str(out / "finetune.json"), json.dumps(record, indent=2))
        return train_copdt(cfg, [str(data_path)], out, resume=True, checkpoint_every=checkpoint_every,
                           report=report, progress=progress, mesh=mesh)

    bank, info = build_bank([(const, subset)], env_layout=model.env_layout)
    bank = sharding.replicate(bank, mesh)
    networks, params = model.networks, model.params
    stage = make_policy_stage(networks, cfg, bank)
    traj_z = sharding.replicate(encode_trajectories(networks, params, bank, cfg.prompt.prompt_len), mesh)
    frozen = frozen_inputs("policy", params, traj_z)
    base = {k: params[k] for k in stage.trainable}
    key_init, key_train = jax.random.split(jax.random.PRNGKey(cfg.seed))
    if method == "lora":
        stage = adapt_stage(stage, lora_cfg)
        adapters = lora.init_adapters(key_init, base, lora_cfg)
        start = {k: adapters.get(k, {}) for k in stage.trainable}
        frozen = {**frozen, lora.BASE_KEY: base}
    else:
        start = base
    record["trainable_parameters"] = lora.count(start)
    record["policy_parameters"] = lora.count(base)
    atomic_write(str(out / "finetune.json"), json.dumps(record, indent=2))
    report(f"fine-tuning ({method}): {record['trainable_parameters']:,} of {record['policy_parameters']:,} policy "
           f"parameters trainable, {cfg.dt.steps} updates")
    stage = sharding.shard_stage(stage, mesh, cfg.dt.batch_size, sharding.STAGE_BATCH_FIELDS["policy"])
    meta = {"config": config_lib.to_dict(cfg), "bank": _bank_meta(info), "stage": "policy",
            "finetune": {k: record[k] for k in ("method", "base_model", "trajectories")}}
    logger = _Logger(out / "logs", enabled=jax.process_index() == 0)
    try:
        state = _run_stage("policy", stage, start, frozen, bank, key_train, Checkpointer(out / "checkpoints" / "policy"),
                           meta, logger, checkpoint_every, resume, report, progress, mesh)
    finally:
        logger.close()
    tuned = lora.merge(base, state.params, lora_cfg) if method == "lora" else state.params
    model_out = save_model(out / "model", cfg, networks, {**params, **tuned}, bank, info)
    report(f"fine-tuned model written to {model_out} ({time.perf_counter() - t0:.1f} s)")
    return model_out


__all__ = ["METHODS", "finetune_copdt", "transfer_config"]
