"""copdt_jax.compiled_code: the count of memory mappings, and releasing compiled CPU code near Linux's cap."""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from copdt_jax import compiled_code

pytestmark = pytest.mark.skipif(compiled_code.mapping_count() is None, reason="needs Linux's /proc")


def _maps() -> int:
    return len(pathlib.Path("/proc/self/maps").read_bytes().splitlines())


def _programs(n: int):
    """n distinct jitted programs of a few unfusable kernels each, and their inputs and expected outputs."""
    x = np.linspace(-1.0, 1.0, 37, dtype=np.float32)
    fns = [jax.jit(lambda v, k=k: jnp.sort(jnp.sin(v * k)) @ jnp.cumsum(v) + k) for k in range(n)]
    expected = [np.sort(np.sin(x * k)) @ np.cumsum(x) + k for k in range(n)]
    return fns, x, expected


def test_mapping_count_matches_proc():
    count, limit = compiled_code.mapping_count()
    assert abs(count - _maps()) <= 2
    assert limit == int(pathlib.Path("/proc/sys/vm/max_map_count").read_text())


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the CPU backend maps compiled code")
def test_release_unmaps_compiled_code_and_functions_stay_usable():
    fns, x, expected = _programs(12)
    before = _maps()
    for f in fns:
        jax.block_until_ready(f(x))
    compiled = _maps()
    assert compiled >= before + 3 * len(fns)  # code, read-only data and data of at least one kernel each

    # far from the cap: nothing happens, the programs stay compiled
    assert compiled_code.release_if_near_limit(headroom=0) is False
    assert _maps() >= compiled - 2

    # within `headroom` of the cap (here: any count): the compiled code goes
    _, limit = compiled_code.mapping_count()
    assert compiled_code.release_if_near_limit(headroom=limit + 1) is True
    assert _maps() <= compiled - 3 * len(fns)
    for f, e in zip(fns, expected):  # they compile again and compute the same
        np.testing.assert_allclose(np.asarray(f(x)), e, rtol=1e-5, atol=1e-5)
