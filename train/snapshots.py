"""Policy snapshots of the behaviour agents: small `.npz` parameter files plus a JSON sidecar.

A snapshot is the acting policy at one point of training: actor parameters, the observation normaliser and
the training statistics of that moment (update, env steps, cost limit, lambda, episode reward/cost). Arrays
are stored flat under their "/"-joined key paths ("actor/mean/params/Dense_0/kernel"), loaded back with
`allow_pickle=False`; the sidecar holds everything needed to rebuild the policy (sizes, architecture).

    save_snapshot(dir, arrays, meta) -> path;   load_snapshot(path) -> (arrays, meta);   list_snapshots(dir)
"""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any, Mapping

import jax
import numpy as np

from eval.report import atomic_write, replaced_atomically

FORMAT = "copdt-behaviour-snapshot/1"
_SEP = "/"


def flatten_tree(tree: Any) -> dict[str, np.ndarray]:
    """Nested dicts of arrays -> {"a/b/c": array}. Only string-keyed dicts are allowed as inner nodes."""
    flat = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        keys = []
        for p in path:
            if not isinstance(p, jax.tree_util.DictKey) or not isinstance(p.key, str) or _SEP in p.key:
                raise TypeError(f"snapshot trees must be nested str-keyed dicts; got path {path}")
            keys.append(p.key)
        flat[_SEP.join(keys)] = np.asarray(leaf)
    return flat


def unflatten_tree(flat: Mapping[str, np.ndarray]) -> dict:
    """Inverse of `flatten_tree`."""
    tree: dict = {}
    for name in sorted(flat):
        node = tree
        *parents, last = name.split(_SEP)
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = np.asarray(flat[name])
    return tree


def snapshot_name(update: int) -> str:
    return f"snapshot_{int(update):07d}"


def save_snapshot(directory: str | os.PathLike, arrays: Any, meta: Mapping[str, Any]) -> pathlib.Path:
    """Writes `<dir>/snapshot_<update>.npz` and `.json` (meta must hold "update"); returns the npz path."""
    directory = pathlib.Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    stem = directory / snapshot_name(meta["update"])
    flat = flatten_tree(arrays)
    sidecar = {"format": FORMAT, **meta, "arrays": {k: [list(v.shape), str(v.dtype)] for k, v in flat.items()}}
    # Sidecar first, npz last, each atomically: a run killed mid-write never leaves a listed snapshot
    # (list_snapshots lists the npz files) without its sidecar, nor a half-written file.
    text = json.dumps(sidecar, indent=1, sort_keys=True, default=_jsonable) + "\n"
    atomic_write(str(stem.with_suffix(".json")), text)
    with replaced_atomically(str(stem.with_suffix(".npz")), ".npz") as tmp, open(tmp, "wb") as f:
        np.savez(f, **flat)
    return stem.with_suffix(".npz")


def _jsonable(x):
    if isinstance(x, (np.generic, np.ndarray)) or hasattr(x, "tolist"):
        return np.asarray(x).tolist()
    if isinstance(x, tuple):
        return list(x)
    raise TypeError(f"not JSON serialisable: {type(x)}")


def load_snapshot(path: str | os.PathLike) -> tuple[dict, dict]:
    """(arrays as nested dicts of numpy arrays, meta) of a snapshot given its .npz or .json path."""
    path = pathlib.Path(path)
    npz, sidecar = path.with_suffix(".npz"), path.with_suffix(".json")
    meta = json.loads(sidecar.read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{sidecar}: not a behaviour snapshot (format {meta.get('format')!r}, want {FORMAT!r})")
    with np.load(npz, allow_pickle=False) as f:
        flat = {k: f[k] for k in f.files}
    return unflatten_tree(flat), meta


def list_snapshots(directory: str | os.PathLike) -> list[pathlib.Path]:
    """The .npz snapshot files of a directory, in training order."""
    return sorted(pathlib.Path(directory).glob("snapshot_*.npz"))


__all__ = ["FORMAT", "flatten_tree", "list_snapshots", "load_snapshot", "save_snapshot", "snapshot_name",
           "unflatten_tree"]
