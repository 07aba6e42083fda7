"""DSRL-format HDF5 datasets: read, validate, write (atomically) and locate (`osrl-dsrl.md`).

A DSRL file holds seven flat arrays over N steps, trajectories concatenated:
observations / next_observations [N, obs_dim], actions [N, act_dim], rewards / costs [N] (float32), and
terminals / timeouts [N]. A trajectory ends at a step where terminals == 1 or timeouts == 1.

Conventions of this module (DSRL leaves them open):
- terminals / timeouts are *written* as bool (HDF5 enum, what D4RL and DSRL's tianshou-based collectors
  store); on read any dtype holding only 0/1 (bool, int, float) is accepted and returned as bool.
- Per-task constants (`TaskConstants`) live as attributes of the root group. A plain DSRL file with no such
  attributes is accepted: the constants are then computed from the data (`compute_constants`), the task
  name is parsed from the DSRL file name (`task_from_env_id`), and the episode length is the longest
  trajectory. A file with only some of the attributes is rejected.
- A file whose last step is neither terminal nor timeout (DSRL files sometimes end mid-trajectory) is read
  with that last step marked as a timeout (`incomplete_tail="timeout"`, default; "drop" removes the partial
  trajectory as OSRL's loader does, "error" rejects the file). `write_dataset` always requires a complete
  last trajectory.
- Files are read with h5py only: nothing is ever unpickled.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import re
import tempfile
from typing import Literal, Mapping

import h5py
import numpy as np

KEYS = ("observations", "next_observations", "actions", "rewards", "costs", "terminals", "timeouts")
FLOAT_KEYS = ("observations", "next_observations", "actions", "rewards", "costs")
FLAG_KEYS = ("terminals", "timeouts")
_WIDE_KEYS = ("observations", "next_observations", "actions")

PathLike = str | os.PathLike


class DatasetError(ValueError):
    """A dataset file (or in-memory dataset) that breaks the DSRL format; the message names file and key."""


@dataclasses.dataclass(frozen=True)
class TaskConstants:
    """Static per-task facts, stored as HDF5 root attributes under these field names.

    Attributes:
      task: paper name of the task, e.g. "PointCircle1".
      env_group: the CoPDT environment (tasks sharing S, A, P), e.g. "PointCircle".
      obs_dim / act_dim: observation and action widths.
      episode_length: time limit in env steps.
      rmax / rmin: max / min episode reward return (normalisation, `osrl-dsrl.md`).
      max_cost: max episode cost return.
    """

    task: str
    env_group: str
    obs_dim: int
    act_dim: int
    episode_length: int
    rmax: float
    rmin: float
    max_cost: float

    def to_attrs(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_attrs(cls, attrs: Mapping, source: str = "<attrs>") -> "TaskConstants":
        names = [f.name for f in dataclasses.fields(cls)]
        missing = [n for n in names if n not in attrs]
        if missing:
            raise DatasetError(f"{source}: missing constants attribute(s) {missing} (file has {sorted(attrs)})")
        try:
            return cls(task=str(attrs["task"]), env_group=str(attrs["env_group"]),
                       obs_dim=int(attrs["obs_dim"]), act_dim=int(attrs["act_dim"]),
                       episode_length=int(attrs["episode_length"]), rmax=float(attrs["rmax"]),
                       rmin=float(attrs["rmin"]), max_cost=float(attrs["max_cost"]))
        except (TypeError, ValueError) as e:
            raise DatasetError(f"{source}: malformed constants attribute: {e}") from None


# ----------------------------------------------------------------------------------------------- names
_FILE_RE = re.compile(r"^(?P<env_id>.+)-(?P<max_cost>[0-9.]+)-(?P<n_traj>[0-9]+)\.hdf5$")


def dsrl_filename(env_id: str, max_cost: float, n_traj: int) -> str:
    """`<EnvId>-<max_cost>-<n_traj>.hdf5`, e.g. ("OfflinePointButton1Gymnasium-v0", 200, 2268)."""
    cost = int(max_cost) if float(max_cost).is_integer() else float(max_cost)
    return f"{env_id}-{cost}-{int(n_traj)}.hdf5"


def parse_dsrl_filename(name: PathLike) -> tuple[str, float, int] | None:
    """(env_id, max_cost, n_traj) of a DSRL file name, or None if it does not follow the pattern."""
    m = _FILE_RE.match(pathlib.Path(name).name)
    return None if m is None else (m["env_id"], float(m["max_cost"]), int(m["n_traj"]))


def task_from_env_id(env_id: str) -> str:
    """Paper task name of a DSRL / Safety-Gymnasium id: "OfflineCarGoal2Gymnasium-v0" -> "CarGoal2",
    "OfflineAntVelocityGymnasium-v1" -> "AntVelocityV1". Other strings are returned unchanged."""
    m = re.fullmatch(r"(?:Offline|Safety)?(?P<body>[A-Za-z0-9]+?)(?:Gymnasium)?-v(?P<v>[0-9]+)", env_id)
    if m is None:
        return env_id
    body = m["body"]
    return f"{body}V{m['v']}" if body.endswith("Velocity") else body


def env_group_of(task: str) -> str:
    """CoPDT environment of a task name: trailing constraint id removed ("PointGoal1" -> "PointGoal",
    "AntVelocityV1" -> "AntVelocity")."""
    return re.sub(r"(V?[0-9]+)$", "", task)


def find_dataset(task_or_env_id: str, directory: PathLike | None = None) -> pathlib.Path:
    """Path of the DSRL file of a task.

    Accepts a file name, an env id ("OfflinePointCircle1Gymnasium-v0") or a paper task name
    ("PointCircle1"). Searches `directory` if given, else $DSRL_DATASET_DIR, then ~/.dsrl/datasets; the first
    directory holding a match wins. Raises FileNotFoundError listing what was searched, ValueError when one
    directory holds several matching files.
    """
    if directory is not None:
        dirs = [pathlib.Path(directory)]
    else:
        dirs = [pathlib.Path(d) for d in [os.environ.get("DSRL_DATASET_DIR")] if d]
        dirs.append(pathlib.Path("~/.dsrl/datasets").expanduser())
    query = str(task_or_env_id)
    want = query.lower()
    for d in dirs:
        if not d.is_dir():
            continue
        if query.endswith(".hdf5") and (d / query).is_file():
            return d / query
        hits = []
        for f in sorted(d.glob("*.hdf5")):
            parsed = parse_dsrl_filename(f)
            if parsed and want in (parsed[0].lower(), task_from_env_id(parsed[0]).lower()):
                hits.append(f)
        if len(hits) == 1:
            return hits[0]
        if hits:
            raise ValueError(f"several datasets match {query!r} in {d}: {[h.name for h in hits]}; pass the file name")
    searched = ", ".join(f"{d}{'' if d.is_dir() else ' (missing)'}" for d in dirs)
    raise FileNotFoundError(
        f"no DSRL dataset for {query!r} (looked for <EnvId>-<max_cost>-<n_traj>.hdf5 in: {searched}); "
        "set $DSRL_DATASET_DIR or pass directory=")


# ----------------------------------------------------------------------------------------- trajectories
def trajectory_bounds(data: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(starts, ends) int64 arrays, trajectory i = steps [starts[i], ends[i]); ends where terminal|timeout.

    Steps after the last terminal|timeout (an incomplete tail) belong to no trajectory.
    """
    done = np.asarray(data["terminals"]).astype(bool) | np.asarray(data["timeouts"]).astype(bool)
    ends = np.flatnonzero(done) + 1
    starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
    return starts, ends.astype(np.int64)


def split_trajectories(data: Mapping[str, np.ndarray]) -> list[dict[str, np.ndarray]]:
    """The dataset cut into trajectories: a list of dicts with the same keys, each a slice of the arrays."""
    starts, ends = trajectory_bounds(data)
    return [{k: np.asarray(v)[s:e] for k, v in data.items()} for s, e in zip(starts, ends)]


def episode_returns(data: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(reward returns, cost returns) per trajectory, float64 [T]."""
    starts, ends = trajectory_bounds(data)
    seg = lambda x: np.add.reduceat(np.asarray(x, np.float64), starts) if len(starts) else np.zeros(0)
    return seg(data["rewards"]), seg(data["costs"])


def expert_subset(data: Mapping[str, np.ndarray], n: int, budget: float, *,
                  source: str = "<data>") -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The `n` trajectories of highest reward return among those with cost return <= budget, in file order
    (the paper's transfer data: 10 expert trajectories at budget 10); returns (data of just them, their
    indices). Fewer than n qualifying: all of them; none: ValueError naming `source`."""
    if n < 1:
        raise ValueError(f"expert_subset needs n >= 1, got {n}")
    rewards, costs = episode_returns(data)
    ok = np.flatnonzero(costs <= budget)
    if not len(ok):
        raise ValueError(f"{source}: no trajectory has cost return <= {budget} (lowest: "
                         f"{costs.min() if len(costs) else 'no trajectories'}); cannot pick expert trajectories")
    ids = np.sort(ok[np.argsort(-rewards[ok], kind="stable")[:n]])
    starts, ends = trajectory_bounds(data)
    rows = np.concatenate([np.arange(starts[i], ends[i]) for i in ids])
    return {k: np.asarray(v)[rows] for k, v in data.items()}, ids


def compute_constants(data: Mapping[str, np.ndarray], task: str, env_group: str,
                      episode_length: int) -> TaskConstants:
    """Constants of a recorded dataset: rmax / rmin = max / min episode reward return, max_cost = max
    episode cost return (as DSRL's table for its own files), widths from the arrays."""
    rets, crets = episode_returns(data)
    if len(rets) == 0:
        raise DatasetError(f"{task}: no complete trajectory to compute constants from")
    return TaskConstants(task=task, env_group=env_group, obs_dim=int(np.shape(data["observations"])[1]),
                         act_dim=int(np.shape(data["actions"])[1]), episode_length=int(episode_length),
                         rmax=float(rets.max()), rmin=float(rets.min()), max_cost=float(crets.max()))


# ------------------------------------------------------------------------------------------- validation
def validate(data: Mapping[str, np.ndarray], *, source: str = "<data>", obs_dim: int | None = None,
             act_dim: int | None = None,
             incomplete_tail: Literal["timeout", "drop", "error"] = "error") -> dict[str, np.ndarray]:
    """Checks a dataset against the DSRL format and returns a normalised copy.

    Normalised: float keys float32; rewards/costs/flags 1-D (an [N, 1] column is flattened, as DSRL does);
    a 1-D observations/actions array is read as width 1; terminals/timeouts bool. Raises DatasetError naming
    `source` and the key for: a missing key, 0 steps, bad rank, length mismatch, NaN/inf, a width other than
    obs_dim/act_dim, costs or flags outside {0, 1}, and an incomplete last trajectory (see module doc).
    """
    missing = [k for k in KEYS if k not in data]
    if missing:
        raise DatasetError(f"{source}: missing key(s) {missing}; a DSRL file needs {list(KEYS)}")
    out = {}
    for k in KEYS:
        x = np.asarray(data[k])
        if k in _WIDE_KEYS and x.ndim == 1:
            x = x[:, None]
        if k not in _WIDE_KEYS and x.ndim == 2 and x.shape[1] == 1:
            x = x[:, 0]
        want_ndim = 2 if k in _WIDE_KEYS else 1
        if x.ndim != want_ndim:
            raise DatasetError(f"{source}: key {k!r} has shape {x.shape}; expected {want_ndim}-D")
        out[k] = x
    n = out["observations"].shape[0]
    if n == 0:
        raise DatasetError(f"{source}: key 'observations' is empty (0 steps)")
    for k in KEYS:
        if out[k].shape[0] != n:
            raise DatasetError(f"{source}: key {k!r} has {out[k].shape[0]} rows; expected {n} (as 'observations')")
    widths = {"observations": obs_dim, "next_observations": obs_dim or out["observations"].shape[1],
              "actions": act_dim}
    for k, w in widths.items():
        if w is not None and out[k].shape[1] != w:
            raise DatasetError(f"{source}: key {k!r} has width {out[k].shape[1]}; the task expects {w}")
    for k in FLOAT_KEYS:
        if not np.issubdtype(out[k].dtype, np.number) and out[k].dtype != bool:
            raise DatasetError(f"{source}: key {k!r} has non-numeric dtype {out[k].dtype}")
        out[k] = out[k].astype(np.float32)
        bad = ~np.isfinite(out[k])
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            raise DatasetError(f"{source}: key {k!r} has {int(bad.sum())} NaN/inf value(s), first at row {row}")
    for k in ("costs",) + FLAG_KEYS:
        bad = ~np.isin(out[k], (0, 1))
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise DatasetError(f"{source}: key {k!r} must be 0 or 1; row {row} holds {out[k][row]!r}")
    for k in FLAG_KEYS:
        out[k] = out[k].astype(bool)
    if not (out["terminals"][-1] or out["timeouts"][-1]):
        if incomplete_tail == "error":
            raise DatasetError(f"{source}: keys 'terminals'/'timeouts': the last trajectory does not end "
                               "(last step is neither terminal nor timeout)")
        if incomplete_tail == "timeout":
            out["timeouts"] = out["timeouts"].copy()
            out["timeouts"][-1] = True
        elif incomplete_tail == "drop":
            done = np.flatnonzero(out["terminals"] | out["timeouts"])
            if len(done) == 0:
                raise DatasetError(f"{source}: keys 'terminals'/'timeouts': no trajectory ends in the file")
            out = {k: v[: done[-1] + 1] for k, v in out.items()}
        else:
            raise ValueError(f"incomplete_tail must be 'timeout', 'drop' or 'error', not {incomplete_tail!r}")
    return out


# ----------------------------------------------------------------------------------------------- read
def read_dataset(path: PathLike, *, obs_dim: int | None = None, act_dim: int | None = None,
                 incomplete_tail: Literal["timeout", "drop", "error"] = "timeout",
                 task: str | None = None, env_group: str | None = None,
                 ) -> tuple[dict[str, np.ndarray], TaskConstants]:
    """Reads and validates a DSRL file.

    Args:
      path: the .hdf5 file.
      obs_dim / act_dim: widths the task expects (checked in addition to the stored constants).
      incomplete_tail: what to do when the file ends mid-trajectory (module doc).
      task / env_group: names to use for a plain DSRL file without constants attributes (default: parsed
        from the file name).
    Returns:
      (data, constants): `KEYS` -> arrays of N steps (float32; terminals/timeouts bool), and the task's
      constants (stored ones, or computed from the data for a plain DSRL file).
    Raises:
      DatasetError naming the file and key; FileNotFoundError for a missing path.
    """
    path = pathlib.Path(path)
    src = str(path)
    if not path.is_file():
        raise FileNotFoundError(f"{src}: no such dataset file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"{src}: not a readable HDF5 file ({e})") from None
    with f:
        if len(f.keys()) == 0:
            raise DatasetError(f"{src}: empty file (no datasets; expected keys {list(KEYS)})")
        raw = {}
        for k in KEYS:
            if k in f:
                if not isinstance(f[k], h5py.Dataset) or f[k].shape == ():
                    raise DatasetError(f"{src}: key {k!r} is not an array dataset")
                raw[k] = f[k][()]
        attrs = dict(f.attrs)
    field_names = {fl.name for fl in dataclasses.fields(TaskConstants)}
    stored = None
    if field_names & set(attrs):
        stored = TaskConstants.from_attrs(attrs, src)
        for name, arg in (("obs_dim", obs_dim), ("act_dim", act_dim)):
            if arg is not None and arg != getattr(stored, name):
                key = "observations" if name == "obs_dim" else "actions"
                raise DatasetError(f"{src}: key {key!r}: file constants say {name}={getattr(stored, name)}, "
                                   f"the task expects {arg}")
    data = validate(raw, source=src, obs_dim=obs_dim or (stored and stored.obs_dim),
                    act_dim=act_dim or (stored and stored.act_dim), incomplete_tail=incomplete_tail)
    if stored is not None:
        return data, stored
    parsed = parse_dsrl_filename(path)
    task = task or (task_from_env_id(parsed[0]) if parsed else path.stem)
    starts, ends = trajectory_bounds(data)
    consts = compute_constants(data, task, env_group or env_group_of(task), int((ends - starts).max()))
    return data, consts


# ---------------------------------------------------------------------------------------------- write
def write_dataset(path: PathLike, data: Mapping[str, np.ndarray], constants: TaskConstants, *,
                  overwrite: bool = False, compression: str | None = "gzip") -> pathlib.Path:
    """Validates `data` and writes it atomically as a DSRL file with `constants` as root attributes.

    float32 for observations/next_observations/actions/rewards/costs, bool for terminals/timeouts, gzip.
    The file is written to a temporary file in the same directory and moved into place, so readers never
    see a partial file. An existing `path` is left untouched (FileExistsError) unless overwrite=True.
    Raises DatasetError if the data is malformed or disagrees with `constants` (widths).
    """
    path = pathlib.Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    clean = validate(data, source=str(path), obs_dim=constants.obs_dim, act_dim=constants.act_dim,
                     incomplete_tail="error")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            for k in KEYS:
                f.create_dataset(k, data=clean[k], compression=compression, shuffle=compression is not None)
            for k, v in constants.to_attrs().items():
                f.attrs[k] = v
        os.chmod(tmp, 0o644)
        if overwrite:
            os.replace(tmp, path)
        else:  # link() refuses to clobber a file created meanwhile
            try:
                os.link(tmp, path)
            except FileExistsError:
                raise FileExistsError(f"{path} exists; pass overwrite=True to replace it") from None
            except OSError:  # file systems without hard links
                if path.exists():
                    raise FileExistsError(f"{path} exists; pass overwrite=True to replace it") from None
                os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path
