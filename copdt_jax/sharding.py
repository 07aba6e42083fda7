"""Data parallelism over a 1-D device mesh (axis "data") with `jax.sharding`: one code path for 1..N devices.

    mesh = make_mesh()                              # every visible device (of every process, once
                                                    # initialize_distributed has run); make_mesh(1): one
    stage = shard_stage(stage, mesh, batch_size)    # a training stage whose per-update batch is sharded
    state = replicate(stage.init(params), mesh)     # parameters / optimiser state: a full copy per device
    state, metrics = stage.run(state, *replicate((frozen, bank, key), mesh))

Training. Parameters, optimiser state, the frozen upstream components, the trajectory bank and the keys are
replicated; inside the scanned update every batch drawn by the stage's sampler is constrained
(`jax.lax.with_sharding_constraint`) to be split along its per-task batch axis (axis 1 of the [M, B, ...]
leaves) over "data". XLA's SPMD partitioner then runs the forward/backward pass of each device's share of
the batch locally and inserts the all-reduce of the gradients; the (replicated) optimiser update is the same
on every device. A sharding constraint never changes values, only where they live, and the sampler runs on
the replicated bank with the same keys, so a run on N devices draws exactly the batches of a 1-device run
and its parameters differ only by the order of floating-point reductions.

Evaluation (`eval.rollout`): the episode axis of the vmapped rollout is split over "data" (the chunk is
padded up to a multiple of the device count, the padding dropped afterwards).

Multi-host: call `initialize_distributed(coordinator, num_processes, process_id)` in every process before
anything touches JAX devices; `jax.devices()` (and so `make_mesh()`) then spans all processes' devices.
Host values placed with `replicate` / `shard_leading` must then be the same in every process.

Checkpoints hold replicated arrays (one copy of each); orbax restores them onto whatever mesh the restoring
target carries, so a run saved on N devices restores on any other device count.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA_AXIS = "data"

# The configuration field holding each training stage's per-task batch size (what must divide by the mesh).
STAGE_BATCH_FIELDS = {"codecs": "codec.batch_size", "prompt": "prompt.batch_size", "policy": "dt.batch_size"}


# ----------------------------------------------------------------------------------------------------------------
# Mesh and shardings


def make_mesh(num_devices: int | None = None, devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh with axis "data" over the first `num_devices` of `devices` (default `jax.devices()`, i.e.
    every device of every process); `num_devices=None` takes them all.

    Raises ValueError if `num_devices` is not a positive integer no larger than the device count, or if,
    with several processes, it leaves some process without a device in the mesh (every process of a
    multi-controller run must take part in every computation).
    """
    devices = list(jax.devices() if devices is None else devices)
    if num_devices is None:
        num_devices = len(devices)
    if isinstance(num_devices, bool) or not isinstance(num_devices, (int, np.integer)) or num_devices < 1:
        raise ValueError(f"the number of devices must be a positive integer, got {num_devices!r}")
    if num_devices > len(devices):
        raise ValueError(f"asked for {num_devices} devices but only {len(devices)} are visible "
                         f"({devices[0].platform if devices else 'none'}); use at most {len(devices)}")
    chosen = devices[:int(num_devices)]
    if jax.process_count() > 1 and {d.process_index for d in chosen} != set(range(jax.process_count())):
        raise ValueError(f"{num_devices} of the {len(devices)} devices leave some of the {jax.process_count()} "
                         f"processes without a device; with several processes use all devices (omit --devices)")
    return jax.make_mesh((len(chosen),), (DATA_AXIS,), axis_types=(jax.sharding.AxisType.Auto,), devices=chosen)


def replicated(mesh: Mesh) -> NamedSharding:
    """A full copy on every device of `mesh`."""
    return NamedSharding(mesh, P())


def data_sharded(mesh: Mesh, axis: int = 0) -> NamedSharding:
    """Split along array axis `axis` (default the leading one) over the mesh's "data" axis, the rest replicated."""
    return NamedSharding(mesh, P(*([None] * axis), DATA_AXIS))


def device_count(mesh: Mesh) -> int:
    """Number of devices along the mesh's "data" axis."""
    return int(mesh.shape[DATA_AXIS])


def describe(mesh: Mesh) -> str:
    """One line for logs: device count, platform, processes."""
    devs = list(mesh.devices.flat)
    kinds = sorted({d.device_kind for d in devs})
    procs = jax.process_count()
    return (f"{len(devs)} device{'s' if len(devs) != 1 else ''} ({devs[0].platform}: {', '.join(kinds)})"
            f"{f' over {procs} processes' if procs > 1 else ''}, mesh axis {DATA_AXIS!r}")


def check_divisible(size: int, mesh: Mesh, field: str) -> None:
    """ValueError naming the configuration `field` unless `size` splits evenly over the mesh's devices."""
    n = device_count(mesh)
    if size % n:
        lower, upper = (size // n) * n, -(-size // n) * n
        hint = f"{lower} or {upper}" if lower > 0 else f"{upper}"
        raise ValueError(f"{field} = {size} is not divisible by the {n} devices of the mesh: data-parallel training "
                         f"splits each task's batch evenly over the devices; set {field} to a multiple of {n} "
                         f"(e.g. {hint}) or use fewer devices (--devices)")


# ----------------------------------------------------------------------------------------------------------------
# Placing pytrees


def _put(x: Any, sharding: NamedSharding) -> Any:
    """`x` (host or device array, or typed PRNG key) placed with `sharding`; a no-op if it already is."""
    if isinstance(x, jax.Array):
        if x.sharding.is_equivalent_to(sharding, x.ndim) and x.committed:
            return x
        if sharding.is_fully_addressable or not x.is_fully_addressable:
            return jax.device_put(x, sharding)
    elif sharding.is_fully_addressable:
        return jax.device_put(x, sharding)
    # Several processes: build the global array from this process's (identical) host copy.
    if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        impl = jax.random.key_impl(x)
        return jax.random.wrap_key_data(_put(jax.random.key_data(x), sharding), impl=impl)
    host = np.asarray(x)
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Every array leaf of `tree` as a full copy on every device of `mesh` (parameters, optimiser state, data)."""
    sharding = replicated(mesh)
    return jax.tree.map(lambda x: _put(x, sharding), tree)


def shard_leading(tree: Any, mesh: Mesh) -> Any:
    """Every array leaf of `tree` split along its leading axis over "data" (ValueError unless it divides)."""
    n = device_count(mesh)
    sharding = data_sharded(mesh)

    def put(x):
        if np.ndim(x) == 0 or np.shape(x)[0] % n:
            raise ValueError(f"cannot split an array of shape {np.shape(x)} along its leading axis over {n} devices")
        return _put(x, sharding)

    return jax.tree.map(put, tree)


def constrain_batch(tree: Any, mesh: Mesh, batch_size: int, axis: int = 1) -> Any:
    """Inside jit: every leaf whose axis `axis` has length `batch_size` (the per-task batch axis of the
    [M, B, ...] training batches) is constrained to be split along it over "data"; other leaves (per-task
    scalars [M], the prompt set [M, P, ...] when P differs from B) are constrained to be replicated."""
    split, whole = data_sharded(mesh, axis), replicated(mesh)

    def one(x):
        if not isinstance(x, jax.Array):
            return x
        target = split if x.ndim > axis and x.shape[axis] == batch_size else whole
        return jax.lax.with_sharding_constraint(x, target)

    return jax.tree.map(one, tree)


# ----------------------------------------------------------------------------------------------------------------
# Training stages


def shard_stage(stage, mesh: Mesh, batch_size: int, field: str = "batch_size"):
    """`stage` (a `copdt_jax.training.Stage`) with `run` and `update` rebuilt for data parallelism on `mesh`:
    batches are split along their per-task batch axis, everything else (state, frozen, bank, key, metrics)
    is replicated. `field` names the configuration field of `batch_size` in the error raised when it does not
    divide by the device count. The jitted functions expect replicated arguments (see `replicate`); the
    other fields of the stage (loss, sampler, optimiser, step counts) are unchanged.
    """
    from copdt_jax.optim import make_scanned_updates, make_update

    check_divisible(batch_size, mesh, field)
    rep = replicated(mesh)

    def sample(bank, key):
        return constrain_batch(stage.sample(bank, key), mesh, batch_size)

    single = make_update(stage.loss, stage.optimizer)

    def update(state, frozen, batch, key):
        return single(state, frozen, constrain_batch(batch, mesh, batch_size), key)

    run = jax.jit(make_scanned_updates(stage.loss, stage.optimizer, sample, stage.updates_per_call),
                  in_shardings=rep, out_shardings=rep)
    return dataclasses.replace(stage, run=run, update=jax.jit(update, out_shardings=rep), sample=sample)


# ----------------------------------------------------------------------------------------------------------------
# Multi-host


class DistributedInitError(RuntimeError):
    """jax.distributed.initialize failed (coordinator unreachable, backends already initialised, ...)."""


_ADDRESS = re.compile(r"^(?P<host>\[[0-9A-Fa-f:.]+\]|[^:\s]+):(?P<port>\d+)$")


def validate_distributed_args(coordinator: str | None, num_processes: int | None,
                              process_id: int | None) -> bool:
    """True if a multi-process run is asked for, False if none of the three is given; ValueError on a bad or
    incomplete combination (all three are needed: HOST:PORT, a count >= 1, 0 <= process_id < count)."""
    given = {"coordinator": coordinator, "num_processes": num_processes, "process_id": process_id}
    if all(v is None for v in given.values()):
        return False
    missing = [k for k, v in given.items() if v is None]
    if missing:
        raise ValueError(f"a multi-process run needs the coordinator address, the process count and this "
                         f"process's id; missing: {', '.join(missing)} "
                         f"(--coordinator HOST:PORT --num-processes N --process-id I)")
    m = _ADDRESS.match(str(coordinator))
    if not m or not 0 < int(m.group("port")) < 65536:
        raise ValueError(f"coordinator address {coordinator!r} is not HOST:PORT with a port in 1..65535")
    for name in ("num_processes", "process_id"):
        v = given[name]
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise ValueError(f"{name} must be an integer, got {v!r}")
    if num_processes < 1:
        raise ValueError(f"num_processes must be at least 1, got {num_processes}")
    if not 0 <= process_id < num_processes:
        raise ValueError(f"process_id must be in 0..{num_processes - 1} for {num_processes} processes, "
                         f"got {process_id}")
    return True


def initialize_distributed(coordinator: str | None, num_processes: int | None, process_id: int | None,
                           local_device_ids: Sequence[int] | None = None, timeout_s: int = 300) -> bool:
    """`jax.distributed.initialize` for a multi-process (multi-host) run; a no-op returning False when all
    three arguments are None. Call it in every process, before anything touches JAX devices; process 0
    hosts the coordinator at `coordinator` ("HOST:PORT", reachable from every process).

    Raises ValueError for bad or incomplete arguments (see `validate_distributed_args`) and
    DistributedInitError (a RuntimeError) if JAX's backends were already initialised or the coordinator
    cannot be reached in `timeout_s`.
    """
    if not validate_distributed_args(coordinator, num_processes, process_id):
        return False
    try:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=int(num_processes),
                                   process_id=int(process_id), local_device_ids=local_device_ids,
                                   initialization_timeout=int(timeout_s))
    except Exception as e:  # JAX raises RuntimeError / XlaRuntimeError with its own wording
        raise DistributedInitError(f"jax.distributed.initialize(coordinator={coordinator!r}, num_processes={num_processes}, "
                           f"process_id={process_id}) failed: {e}") from e
    return True
