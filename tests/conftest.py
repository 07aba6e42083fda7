"""Test setup: a persistent JAX compilation cache (MJX steps take ~20 s to compile on 2 CPU cores)."""

import os
import pathlib

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# The suite compiles far more than it runs (small shapes, few steps): XLA's CPU backend at optimisation level 0
# compiles about twice as fast (a tiny CoPDT training 42 -> 21 s, the 2-device sharding setup 87 -> 44 s, cold,
# this 2-core machine). Set before JAX starts; subprocesses (tests/sharding_runner.py) inherit it. A level
# already in XLA_FLAGS is kept.
if "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

import jax  # noqa: E402

_CACHE = pathlib.Path(os.environ.get("COPDT_JAX_CACHE", pathlib.Path(__file__).resolve().parents[1] / ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

import pytest  # noqa: E402

from copdt_jax import compiled_code  # noqa: E402


@pytest.fixture(autouse=True)
def _unchanged_xla_flags(monkeypatch):
    """The recording commands add a flag to XLA_FLAGS (train.record.use_deterministic_gpu_kernels), and JAX's
    compilation-cache key includes XLA_FLAGS: a test that runs one in-process must not leave the flags changed,
    or every later compilation of its worker misses the entries the other worker wrote."""
    flags = os.environ.get("XLA_FLAGS")
    monkeypatch.setenv("XLA_FLAGS", flags or "")  # records the value (or its absence) to restore afterwards
    if flags is None:
        monkeypatch.delenv("XLA_FLAGS")


@pytest.fixture(autouse=True)
def _compiled_code_below_the_mapping_cap():
    """A worker compiles hundreds of programs; past Linux's cap on memory mappings the next compilation aborts
    it (the slow navigation module reached it after 19 tests). Near the cap, drop the compiled code between
    tests (copdt_jax.compiled_code); what a later test needs loads again from the persistent cache."""
    yield
    compiled_code.release_if_near_limit()


def pytest_addoption(parser):
    parser.addoption("--slow", action="store_true", default=False,
                     help="also run the tests marked slow (every task compiled, long reference comparisons)")


# pytest-xdist (`-n 2 --dist loadgroup` in pyproject): each test module is one group, so that its module-scoped
# fixtures are built once; modules that share compiled functions (tests/_nav_shared.py) share a group.
# The pipeline and finetune tests share one pretrained tiny model (the session fixtures below).
XDIST_GROUPS = {"test_envs_navigation": "navigation", "test_envs_navigation_reference": "navigation",
                "test_pipeline_policy": "tiny_pretrained", "test_finetune": "tiny_pretrained"}


@pytest.fixture(scope="session")
def tiny_data_files(tmp_path_factory):
    """tests/tiny_pretrained.py's three synthetic tasks as DSRL files (read-only for the tests)."""
    from tiny_pretrained import write_data
    return write_data(tmp_path_factory.mktemp("tiny_data"))


@pytest.fixture(scope="session")
def tiny_trained(tiny_data_files, tmp_path_factory):
    """(run dir, loaded model) of `tiny_cfg()` trained on `tiny_data_files`: every stage, once a worker."""
    from tiny_pretrained import tiny_cfg
    from train import pipeline
    out = tmp_path_factory.mktemp("tiny_run")
    model_dir = pipeline.train_copdt(tiny_cfg(), tiny_data_files, out, progress=False, report=lambda s: None)
    return out, pipeline.load_model(model_dir)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if not any(item.iter_markers("xdist_group")):
            module = item.module.__name__.rpartition(".")[2]
            item.add_marker(pytest.mark.xdist_group(XDIST_GROUPS.get(module, module)))
    if config.getoption("--slow") or os.environ.get("COPDT_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow: run with --slow (or COPDT_SLOW=1) for the full fidelity suite")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
