"""The memory mappings that compiled XLA CPU code holds, and releasing them before Linux's cap aborts the process.

On the CPU backend every compiled executable keeps its machine code in memory mappings: about three (code,
read-only data, data) per fused kernel. A compiled MJX step holds many: reset + step of one task take about
3,100 (HopperVelocityV1, AntVelocityV1), 4,700 (PointButton1) and 5,700 (CarGoal2) mappings (this 2-core CPU,
jax 0.10.2). Linux caps a process at `vm.max_map_count` mappings, 65,530 by default. Once a process has
compiled a dozen or so tasks (a multi-task evaluation, a recording of several tasks, a long test module) the
next compilation fails to map its code and XLA aborts the whole process ("Fatal Python error: Aborted" inside
`backend_compile_and_load`), losing everything not yet written.

`release_if_near_limit` drops JAX's compilation caches (`jax.clear_caches`, which unmaps the code; the jitted
functions stay usable and compile again, from the persistent compilation cache where one is set) when fewer
than `headroom` mappings are left. Loops that compile one program per task call it between tasks. It does
nothing where /proc is missing (not Linux) or while the process is far from the cap.
"""

from __future__ import annotations

import gc
import pathlib

import jax

# More than one task's compilation adds (5,700 for CarGoal2's reset + step; a roll-out adds the policy's
# kernels), with room for the small programs that eager calls compile.
DEFAULT_HEADROOM = 25_000

_MAPS = pathlib.Path("/proc/self/maps")
_LIMIT = pathlib.Path("/proc/sys/vm/max_map_count")


def mapping_count() -> tuple[int, int] | None:
    """(memory mappings this process holds, the kernel's cap on them), or None where /proc does not tell."""
    try:
        with _MAPS.open("rb") as f:
            count = sum(1 for _ in f)
        limit = int(_LIMIT.read_text().strip())
    except (OSError, ValueError):
        return None
    return count, limit


def release_if_near_limit(headroom: int = DEFAULT_HEADROOM) -> bool:
    """Clears JAX's compilation caches if fewer than `headroom` mappings are left below the cap; returns
    whether it did. Arrays and jitted functions stay valid; the next call of each jitted function compiles
    again."""
    counts = mapping_count()
    if counts is None or counts[1] - counts[0] >= headroom:
        return False
    jax.clear_caches()
    gc.collect()  # the executables go with their last Python references
    return True
