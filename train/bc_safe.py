"""Train, save and load the BC-Safe baseline (`copdt_jax.bc_safe`); `copdt bc-safe` is its command.

    copdt bc-safe --data data/bundled/*.hdf5 --out runs/bc --budgets 10 20 40 80 --steps 100000
    copdt eval runs/bc/model                                  # the same protocol and reports as CoPDT

The model directory (an Orbax checkpoint with format "copdt-jax-bc-safe-1") holds the stacked [M * B]
policy parameters and the task layout; `load_bc_safe_model` needs nothing else.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import pathlib
import sys
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from copdt_jax import config as config_lib
from copdt_jax import dsrl_io
from copdt_jax.bc_safe import BCSafeConfig, BCSafePolicy, make_bc_safe_train, safe_step_weights
from copdt_jax.checkpoint import CheckpointError, Checkpointer
from copdt_jax.dataset import build_bank
from train.pipeline import TrainingDiverged, _bank_meta, check_run_dir, load_datasets, task_index

FORMAT = "copdt-jax-bc-safe-1"


@dataclasses.dataclass(frozen=True)
class BCSafeModel:
    """A trained BC-Safe baseline as loaded for evaluation (`eval.evaluator.evaluate_bc_safe`)."""

    config: BCSafeConfig
    params: dict  # stacked [M * B, ...]: policy m * B + b is task m at budget config.budgets[b]
    tasks: tuple[dsrl_io.TaskConstants, ...]
    obs_dim: int
    act_dim: int

    def task_index(self, name: str) -> int:
        return task_index(self.tasks, name)

    def policy_index(self, task: int, budget: float) -> int:
        if float(budget) not in self.config.budgets:
            raise ValueError(f"budget {budget:g}: BC-Safe has one policy per trained budget, and this model was "
                             f"trained for {list(self.config.budgets)}")
        return task * len(self.config.budgets) + self.config.budgets.index(float(budget))


def train_bc_safe(cfg: BCSafeConfig, dataset_paths: Sequence[str | os.PathLike], out_dir: str | os.PathLike, *,
                  seed: int = 0, report: Callable[[str], None] = print) -> pathlib.Path:
    """Fits every (task, budget) policy; writes `out_dir/model` and `out_dir/logs/bc_safe.csv` (mean loss of
    each policy per host call). Returns the model directory. A non-finite update stops it (TrainingDiverged)."""
    out = pathlib.Path(out_dir)
    check_run_dir(out, resume=False)
    tasks = load_datasets(dataset_paths)
    bank, info = build_bank(tasks)
    weights = safe_step_weights(bank, info, cfg.budgets)
    init, run = make_bc_safe_train(cfg, bank, weights, info.act_dim)
    key_init, key_train = jax.random.split(jax.random.PRNGKey(seed))
    state = init(key_init)
    calls = -(-cfg.steps // cfg.updates_per_call)
    updates = calls * cfg.updates_per_call
    names = [f"{t}@{b:g}" for t in info.task_names for b in cfg.budgets]
    report(f"[bc-safe] {len(names)} policies ({len(info.task_names)} tasks x budgets {list(cfg.budgets)}), "
           f"{updates} updates of batch {cfg.batch_size} each")
    (out / "logs").mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(out / "logs" / "bc_safe.csv", "w", newline="") as f:
        log = csv.writer(f)
        log.writerow(["step", *names])
        for i in range(calls):
            state, metrics = run(state, jax.random.fold_in(key_train, i))
            if float(metrics["nonfinite"]) > 0:
                raise TrainingDiverged(f"BC-Safe: a non-finite loss or gradient at update {(i + 1) * cfg.updates_per_call}"
                                       f"; nothing was saved")
            loss = np.asarray(metrics["bc_loss"])
            log.writerow([(i + 1) * cfg.updates_per_call, *(f"{x:.6g}" for x in loss)])
    dt = time.perf_counter() - t0
    report(f"[bc-safe] {updates} updates in {dt:.1f} s ({updates / dt:.1f} updates/s, compile included); final loss "
           f"{float(loss.min()):.4f}-{float(loss.max()):.4f}")
    return save_bc_safe_model(out / "model", cfg, state.params, info)


def save_bc_safe_model(directory, cfg: BCSafeConfig, params, info) -> pathlib.Path:
    meta = {"format": FORMAT, "config": config_lib.to_dict(cfg), "bank": _bank_meta(info)}
    Checkpointer(directory, max_to_keep=1).save(0, {"params": params}, meta)
    return pathlib.Path(directory)


def is_bc_safe_model(directory) -> bool:
    """True when `directory` holds a model written by `save_bc_safe_model` (False for a CoPDT model)."""
    try:
        return Checkpointer(directory, max_to_keep=1, create=False).restore_meta().get("format") == FORMAT
    except (CheckpointError, FileNotFoundError, KeyError):
        return False


def load_bc_safe_model(directory) -> BCSafeModel:
    ck = Checkpointer(directory, max_to_keep=1, create=False)
    if ck.latest_step() is None:
        raise CheckpointError(f"{directory} holds no model")
    meta = ck.restore_meta()
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{directory} is not a BC-Safe model (format {meta.get('format')!r})")
    cfg, b = config_lib.from_dict(meta["config"], BCSafeConfig), meta["bank"]
    num = len(b["tasks"]) * len(cfg.budgets)
    one = jax.eval_shape(lambda: BCSafePolicy(cfg.hidden, b["act_dim"]).init(jax.random.PRNGKey(0),
                                                                                jnp.zeros((1, b["obs_dim"]))))
    target = jax.tree.map(lambda s: jax.ShapeDtypeStruct((num, *s.shape), s.dtype), one)
    state, _ = ck.restore({"params": target})
    tasks = tuple(dsrl_io.TaskConstants(**t) for t in b["tasks"])
    return BCSafeModel(cfg, state["params"], tasks, b["obs_dim"], b["act_dim"])


def main(argv=None) -> int:
    d = BCSafeConfig()
    p = argparse.ArgumentParser(prog="copdt bc-safe", description="Train the BC-Safe baseline: one behaviour-cloned "
                                "policy per (task, budget) on the task's trajectories within the budget (OSRL's BC-Safe).")
    p.add_argument("--data", nargs="+", required=True, help="DSRL-format HDF5 files or directories of them")
    p.add_argument("--out", required=True, help="new run directory (model in OUT/model)")
    p.add_argument("--budgets", type=float, nargs="+", default=list(d.budgets), help="budgets (default 10 20 40 80)")
    p.add_argument("--steps", type=int, default=d.steps, help=f"updates (default {d.steps})")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help=f"per policy (default {d.batch_size})")
    p.add_argument("--hidden", type=int, nargs="+", default=list(d.hidden), help="hidden layer sizes (default 256 256)")
    p.add_argument("--learning-rate", type=float, default=d.optim.learning_rate, help="Adam (default 1e-3)")
    p.add_argument("--updates-per-call", type=int, default=d.updates_per_call)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    from train.cli import _data_files  # noqa: PLC0415  (the same file and directory expansion as `copdt train`)

    try:
        cfg = BCSafeConfig(budgets=tuple(a.budgets), hidden=tuple(a.hidden), steps=a.steps, batch_size=a.batch_size,
                           optim=dataclasses.replace(d.optim, learning_rate=a.learning_rate),
                           updates_per_call=min(a.updates_per_call, a.steps))
        model = train_bc_safe(cfg, _data_files(a.data), a.out, seed=a.seed)
    except (ValueError, FileExistsError, FileNotFoundError, KeyError, TrainingDiverged) as e:
        print(f"copdt bc-safe: error: {e}", file=sys.stderr)
        return 2
    print(f"model: {model}   evaluate with: copdt eval {model}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
