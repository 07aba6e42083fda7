"""The CoPDT training pipeline (Algorithm 1) on DSRL-format datasets, with checkpoints, resume and logs.

    model_dir = train_copdt(config.small(), ["data/bundled/A.hdf5", ...], "runs/demo")

Stages run in order (codecs -> prompt -> policy); each runs `updates_per_call` updates per jitted host call
and saves an orbax checkpoint every `checkpoint_every` calls and when it finishes. A killed run started again
with `resume=True` skips finished stages and continues the unfinished one from its last checkpoint (the
data keys are folded from the update counter, so a resumed run draws the same batches). A non-finite loss
stops the run with `TrainingDiverged` naming the stage and update; the checkpoints already written stay.

The finished model (`<out>/model`) carries everything evaluation needs: all parameters, the configuration,
the task layout, each task's deployment prompt tau* and its per-trajectory returns (for hand-set targets).

Devices: every stage trains data-parallel on a 1-D `jax.sharding` mesh (axis "data", see
`copdt_jax.sharding`): each task's batch is split over the devices, parameters and optimiser state are
replicated, and XLA inserts the gradient all-reduce. `mesh=None` means all visible devices (one device is a
1-device mesh: the same code path). The per-task batch sizes must divide by the device count. Checkpoints
and the model hold replicated arrays and restore onto whatever mesh is current (`load_model(..., mesh)`),
so a run may resume, or a model be evaluated, on another device count. With several processes
(`copdt_jax.sharding.initialize_distributed`) only process 0 writes logs and reports.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import os
import pathlib
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from copdt_jax import config as config_lib
from copdt_jax import dsrl_io
from copdt_jax import sharding
from copdt_jax.checkpoint import Checkpointer, CheckpointError
from copdt_jax.dataset import (BankInfo, TrajectoryBank, build_bank, expert_trajectory, prompt_from_trajectory,
                               rtg_support)
from copdt_jax.networks import CoPDTNetworks, init_params, make_copdt_networks
from copdt_jax.types import Prompts
from copdt_jax.training import STAGES, encode_trajectories, frozen_inputs, make_stage


class TrainingDiverged(RuntimeError):
    """A stage produced a non-finite loss or gradient."""


def task_index(tasks: Sequence[dsrl_io.TaskConstants], name: str) -> int:
    """Position of task `name` among a model's tasks (KeyError naming the tasks it was trained on)."""
    names = [t.task for t in tasks]
    if name not in names:
        raise KeyError(f"task {name!r} is not in this model; it was trained on {names}")
    return names.index(name)


@dataclasses.dataclass(frozen=True)
class Model:
    """A trained CoPDT model as loaded for deployment."""

    config: config_lib.CoPDTConfig
    networks: CoPDTNetworks
    params: dict
    deploy: dict  # arrays: prompts (Prompts [M, L]), reward_scale [M], task_env [M], obs_mask, act_mask, ...
    tasks: tuple[dsrl_io.TaskConstants, ...]
    env_names: tuple[str, ...]
    env_dims: tuple[tuple[int, int], ...] = ()  # (obs_dim, act_dim) per environment

    @property
    def env_layout(self) -> tuple[tuple[str, int, int], ...]:
        """(environment, obs_dim, act_dim) per environment, for `build_bank(..., env_layout=...)`."""
        return tuple((e, o, a) for e, (o, a) in zip(self.env_names, self.env_dims))

    def task_index(self, name: str) -> int:
        return task_index(self.tasks, name)


def load_datasets(paths: Sequence[str | os.PathLike]) -> list[tuple[dsrl_io.TaskConstants, dict]]:
    """Reads and validates every file (errors name the file and key); one file per task."""
    if not paths:
        raise ValueError("no dataset files given")
    out, seen = [], {}
    for p in paths:
        data, const = dsrl_io.read_dataset(p)
        if const.task in seen:
            raise ValueError(f"task {const.task} given twice: {seen[const.task]} and {p}")
        seen[const.task] = p
        out.append((const, data))
    return out


def _bank_meta(info: BankInfo) -> dict:
    return {"tasks": [dataclasses.asdict(c) for c in info.constants], "env_names": list(info.env_names),
            "env_obs_dims": list(info.env_obs_dims), "env_act_dims": list(info.env_act_dims),
            "obs_dim": info.obs_dim, "act_dim": info.act_dim}


class _Logger:
    """Appends metrics to <dir>/<stage>.csv and TensorBoard event files under <dir>/tb."""

    def __init__(self, directory: pathlib.Path, enabled: bool = True):
        """enabled=False (the non-primary processes of a multi-process run): writes nothing."""
        self.directory = directory
        self.tb = None
        if not enabled:
            return
        from tensorboardX import SummaryWriter

        directory.mkdir(parents=True, exist_ok=True)
        self.tb = SummaryWriter(str(directory / "tb"))

    def log(self, stage: str, step: int, metrics: dict) -> None:
        if self.tb is None:
            return
        path = self.directory / f"{stage}.csv"
        row = {"step": step, **{k: float(v) for k, v in sorted(metrics.items())}}
        new = not path.exists()
        with open(path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(row))
            if new:
                w.writeheader()
            w.writerow(row)
        for k, v in row.items():
            if k != "step":
                self.tb.add_scalar(f"{stage}/{k}", v, step)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def _run_stage(name, stage, params, frozen, bank, key, ck: Checkpointer, meta: dict, logger: _Logger,
               checkpoint_every: int, resume: bool, report: Callable[[str], None], progress: bool, mesh):
    # `stage` is sharded for `mesh` (sharding.shard_stage); its compiled run takes replicated arguments.
    state = sharding.replicate(stage.init(params), mesh)
    frozen, bank, key = sharding.replicate((frozen, bank, key), mesh)
    if resume and ck.latest_step() is not None:
        state, saved = ck.restore(state)
        as_json = lambda x: json.loads(json.dumps(x))  # tuples -> lists, as stored
        if saved.get("config") != as_json(meta["config"]) or saved.get("bank") != as_json(meta["bank"]):
            raise CheckpointError(f"checkpoint {ck.directory} was written for another configuration or task set")
        if saved.get("done"):
            report(f"[{name}] finished earlier at update {int(state.step)}; skipped")
            return state
        report(f"[{name}] resuming at update {int(state.step)}")
    calls = -(-max(stage.steps - int(state.step), 0) // stage.updates_per_call)
    t0 = time.perf_counter()
    compiled = stage.run.lower(state, frozen, bank, key).compile()
    compile_s = time.perf_counter() - t0
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=calls, desc=f"{name}", unit="call", leave=False)
    run_s = 0.0
    for i in range(calls):
        key_i = sharding.replicate(jax.random.fold_in(key, int(state.step)), mesh)
        t1 = time.perf_counter()
        new_state, metrics = compiled(state, frozen, bank, key_i)
        metrics = jax.device_get(metrics)
        run_s += time.perf_counter() - t1
        if metrics["nonfinite"] > 0:
            last = ck.latest_step()
            where = f"{ck.directory}/{last}" if last is not None else "none written yet for this stage"
            raise TrainingDiverged(
                f"stage {name!r} hit a non-finite loss/gradient/parameter after update {int(state.step)} "
                f"(updates past it were skipped); last good checkpoint: {where}")
        state = new_state
        logger.log(name, int(state.step), metrics)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{metrics['loss']:.4f}")
        last_call = i == calls - 1
        if last_call or (i + 1) % checkpoint_every == 0:
            ck.save(int(state.step), state, {**meta, "done": bool(last_call)})
    if bar is not None:
        bar.close()
    if calls == 0:
        ck.save(int(state.step), state, {**meta, "done": True})
    ups = calls * stage.updates_per_call / run_s if run_s > 0 else float("nan")
    report(f"[{name}] {int(state.step)} updates; compile {compile_s:.1f} s, run {run_s:.1f} s ({ups:.1f} updates/s)")
    return state


def _active_stages(cfg: config_lib.CoPDTConfig) -> list[str]:
    return [s for s in STAGES if not (s == "prompt" and not cfg.prompt.has_encoder)]


def _stage_batch_size(cfg: config_lib.CoPDTConfig, name: str) -> int:
    """The per-task batch size of a stage, read from its field in `sharding.STAGE_BATCH_FIELDS`."""
    return functools.reduce(getattr, sharding.STAGE_BATCH_FIELDS[name].split("."), cfg)


def check_batch_sizes(cfg: config_lib.CoPDTConfig, mesh, stages: Sequence[str] = STAGES) -> None:
    """ValueError naming the configuration field if a trained stage's per-task batch does not divide by the
    mesh's device count (data parallelism splits every task's batch evenly over the devices)."""
    for name in _active_stages(cfg):
        if name in stages:
            sharding.check_divisible(_stage_batch_size(cfg, name), mesh, sharding.STAGE_BATCH_FIELDS[name])


def check_run_dir(out: pathlib.Path, resume: bool) -> None:
    """FileExistsError if `out` already holds files and this is not a resumed run (nothing is overwritten)."""
    if out.exists() and any(out.iterdir()) and not resume:
        raise FileExistsError(f"{out} already holds a run; pass resume=True (--resume) to continue it, or pick another directory")


def train_copdt(cfg: config_lib.CoPDTConfig, dataset_paths: Sequence[str | os.PathLike], out_dir: str | os.PathLike, *,
                stages: Sequence[str] = STAGES, resume: bool = False, checkpoint_every: int = 10,
                report: Callable[[str], None] = print, progress: bool = True, mesh=None) -> pathlib.Path:
    """Trains the requested stages (in Algorithm 1's order) and writes the deployable model; returns its dir.

    mesh: the `jax.sharding.Mesh` (axis "data", `copdt_jax.sharding.make_mesh`) to train data-parallel on;
    None: all visible devices. The per-task batch sizes (codec/prompt/dt.batch_size) must divide by its
    device count (ValueError otherwise). On one device this is the plain single-device run.
    """
    out = pathlib.Path(out_dir)
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        raise ValueError(f"unknown stage(s) {unknown}; choose from {list(STAGES)}")
    mesh = sharding.make_mesh() if mesh is None else mesh
    check_batch_sizes(cfg, mesh, stages)
    primary = jax.process_index() == 0
    if not primary:
        report = lambda s: None  # noqa: E731  (process 0 reports for all)
    check_run_dir(out, resume)
    if jax.process_count() > 1:  # every process has checked `out` before process 0 writes into it
        from jax.experimental import multihost_utils
        multihost_utils.sync_global_devices("copdt train_copdt: output directory checked")
    report(f"training on {sharding.describe(mesh)}")
    tasks = load_datasets(dataset_paths)
    t0 = time.perf_counter()
    bank, info = build_bank(tasks)
    networks = make_copdt_networks(cfg, len(info.env_names), info.obs_dim, info.act_dim)
    key = jax.random.PRNGKey(cfg.seed)
    key_init, key_train = jax.random.split(key)
    # Initialise with an "rbg" key derived from the seed: the same parameters every time, and on XLA:CPU the
    # jitted initialisation compiles faster than with threefry (62 s vs 102 s measured on a loaded 2-core CPU).
    key_init = jax.random.wrap_key_data(jax.random.bits(key_init, (4,), jnp.uint32), impl="rbg")
    params = sharding.replicate(jax.jit(lambda k: init_params(networks, k))(key_init), mesh)
    bank = sharding.replicate(bank, mesh)
    report(f"{len(info.task_names)} tasks in {len(info.env_names)} environments, "
           f"{int(bank.traj_start.shape[0])} trajectories, {int(bank.obs.shape[0])} rows; "
           f"data + parameter initialisation {time.perf_counter() - t0:.1f} s")
    meta = {"config": config_lib.to_dict(cfg), "bank": _bank_meta(info)}
    logger = _Logger(out / "logs", enabled=primary)
    traj_z = None
    try:
        for i, name in enumerate(STAGES):
            if name not in _active_stages(cfg):  # no prompt encoder to train
                continue
            stage = make_stage(name, networks, cfg, bank)
            if name == "policy":
                traj_z = sharding.replicate(encode_trajectories(networks, params, bank, cfg.prompt.prompt_len), mesh)
            ck = Checkpointer(out / "checkpoints" / name)
            if name in stages:
                stage = sharding.shard_stage(stage, mesh, _stage_batch_size(cfg, name), sharding.STAGE_BATCH_FIELDS[name])
                state = _run_stage(name, stage, params, frozen_inputs(name, params, traj_z), bank,
                                   jax.random.fold_in(key_train, i), ck, {**meta, "stage": name}, logger,
                                   checkpoint_every, resume, report, progress, mesh)
            else:  # not asked to train: take it from a finished earlier run (onto the current mesh)
                state = sharding.replicate(stage.init(params), mesh)
                if ck.latest_step() is None:
                    raise CheckpointError(f"stage {name!r} was not asked for and {ck.directory} has no checkpoint of it")
                state, _ = ck.restore(state)
            params = {**params, **state.params}
    finally:
        logger.close()
    return save_model(out / "model", cfg, networks, params, bank, info)


def save_model(directory, cfg, networks, params, bank: TrajectoryBank, info: BankInfo,
               prompt_budget: float = 10.0) -> pathlib.Path:
    """Writes the deployable model: params + per-task deployment data + configuration and task layout.

    Each task's prompt tau* is its highest-return trajectory with cost return <= prompt_budget (the lowest
    budget of the paper's protocol), the first `prompt.prompt_len` steps of it.
    """
    directory = pathlib.Path(directory)
    prompt_ids = [expert_trajectory(bank, m, prompt_budget) for m in range(len(info.task_names))]
    prompts = jax.tree.map(lambda *xs: jnp.stack(xs), *[prompt_from_trajectory(bank, i, cfg.prompt.prompt_len)
                                                       for i in prompt_ids])
    deploy = {"prompts": prompts, "reward_scale": bank.reward_scale, "task_env": bank.task_env,
              "obs_mask": bank.obs_mask, "act_mask": bank.act_mask, "traj_task": bank.traj_task,
              "traj_return": bank.traj_return, "traj_cost_return": bank.traj_cost_return}
    deploy["rtg_low"], deploy["rtg_high"] = rtg_support(bank, cfg.dt.max_timestep)
    meta = {"config": config_lib.to_dict(cfg), "bank": _bank_meta(info), "prompt_trajectories": prompt_ids,
            "prompt_budget": prompt_budget, "format": "copdt-jax-model-1"}
    ck = Checkpointer(directory, max_to_keep=1)
    ck.save(0, {"params": params, "deploy": deploy}, meta)
    return directory


def load_model(directory: str | os.PathLike, mesh=None) -> Model:
    """Loads a model written by `save_model`; needs nothing else (configuration and layout are inside).

    The arrays are restored replicated on `mesh` (default: all visible devices), whatever device count the
    model was saved from.
    """
    ck = Checkpointer(directory, max_to_keep=1, create=False)
    if ck.latest_step() is None:
        raise CheckpointError(f"{directory} holds no CoPDT model (expected the 'model' folder of a training run)")
    meta = ck.restore_meta()
    if meta.get("format") != "copdt-jax-model-1":
        raise CheckpointError(f"{directory} is not a CoPDT model (format {meta.get('format')!r})")
    cfg = config_lib.from_dict(meta["config"])
    b = meta["bank"]
    tasks = tuple(dsrl_io.TaskConstants(**t) for t in b["tasks"])
    networks = make_copdt_networks(cfg, len(b["env_names"]), b["obs_dim"], b["act_dim"])
    expected = jax.eval_shape(lambda: init_params(networks, jax.random.PRNGKey(0)))
    state = _restore_as_saved(ck, expected, sharding.make_mesh() if mesh is None else mesh)
    if "env_obs_dims" in b:
        env_dims = tuple(zip(b["env_obs_dims"], b["env_act_dims"]))
    else:  # models written before the layout was stored: every environment had a task then
        dims = {t.env_group: (t.obs_dim, t.act_dim) for t in tasks}
        env_dims = tuple(dims[e] for e in b["env_names"])
    return Model(cfg, networks, state["params"], state["deploy"], tasks, tuple(b["env_names"]), env_dims)


def _restore_as_saved(ck: Checkpointer, expected_params, mesh) -> dict:
    """Restores {"params", "deploy"} as saved (shapes and dtypes from the checkpoint's metadata) replicated
    onto `mesh`, checking the params against the configuration's structure."""
    import orbax.checkpoint as ocp

    step = ck.latest_step()
    saved = ocp.StandardCheckpointHandler().metadata(pathlib.Path(ck.directory) / str(step) / "state")
    target = jax.tree.map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=sharding.replicated(mesh)), saved)
    out = ck._manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target)))
    state = out["state"]
    if jax.tree.structure(state["params"]) != jax.tree.structure(expected_params):
        raise CheckpointError(f"{ck.directory}: parameters do not match the stored configuration")
    prompts = state["deploy"]["prompts"]
    if isinstance(prompts, dict):
        state["deploy"]["prompts"] = Prompts(**prompts)
    return state
