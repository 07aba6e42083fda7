"""Registry of the MJX safety tasks: one name -> TaskSpec map, accepting paper, Safety-Gymnasium and DSRL ids."""

from __future__ import annotations

import dataclasses
import difflib
import importlib
from typing import Any

from envs.base import Env, TaskSpec

# Modules that define the task families; each exposes `TASK_SPECS: list[TaskSpec]`.
_FAMILY_MODULES = ("envs.velocity", "envs.navigation")

_SPECS: dict[str, TaskSpec] = {}  # canonical name -> spec
_ALIASES: dict[str, str] = {}  # any accepted name (lower-cased) -> canonical name
_loaded = False


def register(spec: TaskSpec) -> None:
    """Adds a task; every alias of it must be new."""
    for alias in spec.aliases:
        key = alias.lower()
        if key in _ALIASES and _ALIASES[key] != spec.name:
            raise ValueError(f"task name {alias!r} is already registered for {_ALIASES[key]!r}")
    _SPECS[spec.name] = spec
    for alias in spec.aliases:
        _ALIASES[alias.lower()] = spec.name


def _load_families() -> None:
    global _loaded
    if _loaded:
        return
    _loaded = True
    for module_name in _FAMILY_MODULES:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as e:  # a family not built yet
            if e.name != module_name:
                raise
            continue
        for spec in module.TASK_SPECS:
            register(spec)


def names() -> list[str]:
    """Canonical names of all registered tasks."""
    _load_families()
    return sorted(_SPECS)


def resolve(name: str) -> str:
    """Canonical name for any accepted form of a task name; an unknown name lists the close matches."""
    _load_families()
    canonical = _ALIASES.get(str(name).lower())
    if canonical is None:
        everything = sorted({a for s in _SPECS.values() for a in s.aliases})
        close = difflib.get_close_matches(str(name), everything, n=5, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else f"; known tasks: {', '.join(names())}"
        raise KeyError(f"unknown task {name!r}{hint}")
    return canonical


def spec(name: str) -> TaskSpec:
    """The TaskSpec (sizes, episode length, environment group, DSRL constants) of a task."""
    return _SPECS[resolve(name)]


def make(name: str, **options: Any) -> Env:
    """Builds the task's environment; `options` override the task's defaults (e.g. `cost_threshold=2.0`)."""
    task = with_options(spec(name), **options)
    return task.factory(**task.options)


def with_options(task: TaskSpec, **options: Any) -> TaskSpec:
    """A copy of `task` whose defaults are overridden (e.g. a new velocity threshold, `envs.CPU_SAFE_SOLVER`);
    TypeError naming an option the task does not take."""
    unknown = set(options) - set(task.options)
    if unknown:
        raise TypeError(
            f"task {task.name!r} got unknown option(s) {sorted(unknown)}; it accepts {sorted(task.options)}"
        )
    return dataclasses.replace(task, options={**task.options, **options})
