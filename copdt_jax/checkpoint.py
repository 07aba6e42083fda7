"""Orbax checkpoints of training state that carry their configuration.

A checkpoint directory holds numbered steps (`<dir>/<step>/`), each with the state pytree and a JSON `meta`
record (configuration, task layout, stage). Orbax writes a step to a temporary folder and renames it when
complete, so a run killed mid-save leaves the previous steps intact; `latest_step` only sees finished ones.

Orbax refuses zero-size arrays (MJX states have some, e.g. `act` of a model without stateful actuators), so
each is stored as a 0-d stand-in of its dtype and rebuilt, empty, from the restore target's shape.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable or does not match what the caller expects."""


class Checkpointer:
    """Saves and restores (state, meta) pairs under one directory, keeping the newest `max_to_keep`."""

    def __init__(self, directory: str | os.PathLike, max_to_keep: int = 3, create: bool = True):
        """create=False (for reading) raises CheckpointError if `directory` does not exist, and makes nothing."""
        self.directory = os.path.abspath(os.fspath(directory))
        if not create and not os.path.isdir(self.directory):
            raise CheckpointError(f"{self.directory} does not exist")
        self._manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=create))

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def save(self, step: int, state: Any, meta: dict) -> None:
        state = jax.tree.map(lambda x: jnp.zeros((), x.dtype) if _is_empty(x) else x, state)
        self._manager.save(int(step), args=ocp.args.Composite(
            state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)))
        self._manager.wait_until_finished()

    def restore_meta(self, step: int | None = None) -> dict:
        step = self._resolve(step)
        return self._manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]

    def restore(self, target: Any, step: int | None = None) -> tuple[Any, dict]:
        """Restores the state into the structure (and shapes/dtypes) of `target`."""
        step = self._resolve(step)
        abstract = jax.tree.map(
            lambda x: jax.ShapeDtypeStruct((), x.dtype) if _is_empty(x) else ocp.utils.to_shape_dtype_struct(x),
            target)
        try:
            out = self._manager.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()))
        except Exception as e:  # orbax raises assorted errors on a structure/shape mismatch
            raise CheckpointError(
                f"checkpoint {self.directory}/{step} does not match the expected state "
                f"(another configuration or task set?): {e}") from e
        state = jax.tree.map(lambda x, t: jnp.zeros(t.shape, t.dtype) if _is_empty(t) else x, out["state"], target)
        return state, out["meta"]

    def _resolve(self, step: int | None) -> int:
        if step is None:
            step = self.latest_step()
        if step is None or step not in self._manager.all_steps():
            raise CheckpointError(f"no checkpoint{'' if step is None else f' at step {step}'} in {self.directory}")
        return step

    def close(self) -> None:
        self._manager.close()


def _is_empty(x: Any) -> bool:
    return int(np.prod(np.shape(x))) == 0 and np.ndim(x) > 0
