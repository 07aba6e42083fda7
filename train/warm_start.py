"""Warm starts of behaviour agents from a policy snapshot (`train.snapshots`).

A run started with `init_from=<snapshot>` begins with that snapshot's actor (mean network and log-std) and
observation normaliser instead of fresh ones; its critics and optimiser start fresh, since snapshots keep
only what acts. `critic_warmup_updates` (a `PPOLagConfig` field) then lets the fresh critics learn the
policy's values for a few updates before the actor moves: a fresh critic's advantages are noise, and PPO
would spend its first updates undoing the snapshot.

A plain snapshot can start a Sauté agent (`saute_budget_max > 0`, whose observation carries one more
feature, the budget left as a fraction of budget_max, `envs.BudgetWrapper`) or a speed-commanded one
(`target_speed_max > 0`, the feature its target speed over target_speed_max, `envs.SpeedTargetWrapper`): the
first layer gets a zero row for the new feature, so the warm-started policy acts exactly as the snapshot did
whatever its budget or target, and training teaches it to use the feature. This is the recipe for behaviour
agents that sprint while budget lasts, or walk at a commanded speed: train a fast unconstrained (or
reckless Lagrangian) agent, then a Sauté or speed-commanded agent from it. The new feature's normaliser
statistics start as those of the uniform distribution over its range (`train.ppo_config.augmented_feature`:
U(0, 1) for a budget left over budget_max, mean 1/2 and variance 1/12; U(min / max, 1) for a target speed),
and with the snapshot's count (below) they stay near them.

The normaliser keeps the snapshot's statistics with their full count, so the new run's observations move them
only as much as they would have moved the snapshot's own run. Capping the count at one update's batch, as this
module did before 2026-12-22, undid strong agents: every env of a new run starts its first episode at the
task's reset (staggering shifts only the step counter), so the first batches are standing starts, and a
normaliser weighted toward them feeds the actor inputs it was not trained on. A Walker2dVelocityV1 runner
(snapshot 550 of `data/behaviour-partial/Walker2dVelocityV1/cpu-20261222-runner`, out of the tree since
2026-12-23, `git checkout 28d5847 -- DIR`: 3,840-4,050 reward at cost about 860 in the 5 of 8 greedy episodes
in which it did not fall) warm-started for 25 updates of 256 envs with the capped count ran at 3,180-3,230
reward and cost 480-530; with the full count at 3,920-4,030 and cost 840-850, and it did not fall (this CPU, 8
greedy episodes each; with the count capped and the actor frozen for all 25 updates it fell in 2 of 8: the
normaliser alone does it; `benchmarks/results/cpu-2core-20261222-record.jsonl`).

    actor, norm = load_warm_start(path, obs_size, action_size, config)   # ValueError names the file
"""

from __future__ import annotations

import os
import pathlib

import numpy as np

from train.networks import Normaliser
from train.ppo_config import augmented_feature
from train.snapshots import load_snapshot


def _first_layer(mean_params: dict) -> str:
    """Name of the first Dense layer of an actor's mean network ("Dense_0")."""
    return min(mean_params["params"], key=lambda name: int(name.rsplit("_", 1)[-1]))


def load_warm_start(path: str | os.PathLike, obs_size: int, action_size: int, config) -> tuple[dict, Normaliser]:
    """(actor params, Normaliser) of the snapshot at `path`, fitted to a run of `config` whose policy sees
    `obs_size` features and acts with `action_size` (see the module docstring).

    Raises ValueError naming the file and what differs when the snapshot cannot start this run: other hidden
    sizes, activation or action size, or an observation size that is neither the run's nor one less than a
    Sauté or speed-commanded run's.
    """
    path = pathlib.Path(path)
    if path.suffix not in (".npz", ".json"):
        path = path.with_suffix(".npz")
    if not path.with_suffix(".npz").is_file() or not path.with_suffix(".json").is_file():
        raise ValueError(f"--init-from {path}: no snapshot there (want snapshot_<update>.npz with its .json "
                         "sidecar, as a behaviour run writes them)")
    arrays, meta = load_snapshot(path)
    where = f"--init-from {path.with_suffix('.npz')}"
    want = {"hidden_sizes": list(config.hidden_sizes), "activation": config.activation,
            "action_size": int(action_size)}
    for key, value in want.items():
        if meta.get(key) != value:
            raise ValueError(f"{where}: its {key} is {meta.get(key)!r}, this run's is {value!r}; a warm start "
                             f"needs the same network (pass --ppo {key}=... to match, or another snapshot)")
    feature = augmented_feature(config)
    src_obs = int(meta["observation_size"])
    if src_obs not in (obs_size, obs_size - 1) or (src_obs == obs_size - 1 and feature is None):
        raise ValueError(f"{where}: its policy sees {src_obs} observation features, this run's sees {obs_size}"
                         + (" (a Sauté or speed-commanded run may start from a plain snapshot of the same task: "
                            "one feature fewer)" if feature is not None else "")
                         + "; is it a snapshot of another task?")
    src_feature = augmented_feature(meta.get("config", {})) if src_obs == obs_size else None
    if src_feature is not None and (feature is None or src_feature[0] != feature[0]):
        raise ValueError(f"{where}: its policy's last observation feature is a {src_feature[0].replace('_', ' ')}, "
                         f"this run's is " + ("none" if feature is None else f"a {feature[0].replace('_', ' ')}")
                         + "; start from a plain snapshot or one of the same kind")
    actor = {"mean": arrays["actor"]["mean"], "log_std": np.asarray(arrays["actor"]["log_std"], np.float32)}
    norm = {k: np.asarray(v, np.float32) for k, v in arrays["obs_norm"].items()}
    if src_obs == obs_size - 1:  # plain -> Sauté / speed-commanded: the new feature enters with zero weights
        first = _first_layer(actor["mean"])
        layer = dict(actor["mean"]["params"][first])
        kernel = np.asarray(layer["kernel"])
        layer["kernel"] = np.concatenate([kernel, np.zeros((1, kernel.shape[1]), kernel.dtype)], 0)
        actor["mean"] = {"params": {**actor["mean"]["params"], first: layer}}
        _, lo, hi = feature  # the feature's statistics: those of U(lo, hi)
        norm["mean"] = np.append(norm["mean"], np.float32((lo + hi) / 2.0))
        norm["var"] = np.append(norm["var"], np.float32((hi - lo) ** 2 / 12.0))
    return actor, Normaliser(**norm)


__all__ = ["load_warm_start"]
