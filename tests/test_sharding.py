"""Data parallelism with jax.sharding: training on 2 devices equals training on 1 (every stage), episodes
split over 2 devices give the returns of 1, checkpoints and the model of a 2-device run restore (and
resume) in this 1-device process, and bad device / multi-process arguments give clear errors.

The 2-device half runs in a subprocess (tests/sharding_runner.py) with
XLA_FLAGS=--xla_force_host_platform_device_count=2, since this process's JAX already has one CPU device;
while it runs, this process trains the same configuration on its one device as the reference. Arrays come
back through an .npz file read with allow_pickle=False.
"""

import json
import os
import pathlib
import shutil
import subprocess
import sys
import types

import jax
import numpy as np
import pytest

from copdt_jax import sharding
from eval.rollout import chunk_size
from tests.sharding_runner import STEPS, flatten, tiny_cfg, write_data
from train import cli, pipeline

RUNNER = pathlib.Path(__file__).resolve().parent / "sharding_runner.py"
RTOL, ATOL = 1e-5, 1e-6  # 2 devices vs 1: the gradient all-reduce sums in another order


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("sharding")
    files = write_data(root / "data")
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env = {**os.environ, "XLA_FLAGS": flags.strip()}
    log_path = root / "runner.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen([sys.executable, str(RUNNER), str(root / "data"), str(root / "out")], env=env,
                                stdout=log, stderr=subprocess.STDOUT)
        try:  # meanwhile, the 1-device reference: the same configuration on this process's one device
            log1 = []
            model1 = pipeline.load_model(pipeline.train_copdt(tiny_cfg(), files, root / "run1", progress=False,
                                                              report=log1.append))
            proc.wait(timeout=900)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert proc.returncode == 0, log_path.read_text()[-6000:]
    arrays = dict(np.load(root / "out" / "arrays.npz", allow_pickle=False))
    report = json.loads((root / "out" / "report.json").read_text())
    return types.SimpleNamespace(root=root, files=files, model1=model1, log1=log1, arrays=arrays, report=report)


def _assert_trees_close(expected: dict, actual: dict, rtol=RTOL, atol=ATOL):
    assert sorted(expected) == sorted(actual)
    for k in expected:
        np.testing.assert_allclose(actual[k], expected[k], rtol=rtol, atol=atol, err_msg=k)


def test_every_stage_trains_on_two_devices_as_on_one(runs):
    rep = runs.report
    assert rep["device_count"] == 2
    assert rep["log2"][0].startswith("training on 2 devices") and runs.log1[0].startswith("training on 1 device")
    for name in ("codecs", "prompt", "policy"):
        seen = rep["stages"][name]
        assert seen["mesh_devices"] == 2
        # Parameters, optimiser state and step: one full copy on each of the 2 devices.
        assert seen["state"] == {"specs": ["P()"], "fully_replicated": True, "num_devices": [2]}, name
        assert int(runs.arrays[f"{name}.step"]) == STEPS
        # The sampled batch: per-task batch axis (axis 1) split over "data"; per-task scalars replicated.
        for path, spec in seen["batch"].items():
            per_task = path.split(".")[-1] in ("task", "env", "reward_scale")
            prompt_set = ".prompts." in path  # [M, P, L, ...] with P = 2 prompts per task != B = 4
            assert spec == ("P()" if per_task or prompt_set else "P(None, 'data')"), (name, path, spec)
    assert rep["stages"]["policy"]["batch"]["[1]"] == "P(None, 'data')"  # tau* indices of the batch items
    assert rep["stages"]["codecs"]["all_reduce_in_hlo"], "expected XLA to all-reduce the gradients"
    assert rep["model2_params"] == {"specs": ["P()"], "fully_replicated": True, "num_devices": [2]}
    p2 = {k: v for k, v in runs.arrays.items() if k.startswith("p2")}
    _assert_trees_close(p2, flatten(runs.model1.params, "p2"))


def test_batch_not_divisible_by_devices_is_refused(runs):
    msg = runs.report["indivisible_error"]
    assert msg and "dt.batch_size = 3" in msg and "2 devices" in msg
    fake_mesh = types.SimpleNamespace(shape={"data": 3})  # check_batch_sizes reads only the device count
    with pytest.raises(ValueError, match=r"codec\.batch_size = 8 is not divisible by the 3 devices"):
        pipeline.check_batch_sizes(tiny_cfg(), fake_mesh)
    pipeline.check_batch_sizes(tiny_cfg(), types.SimpleNamespace(shape={"data": 4}))  # 8, 4, 4 all divide


def test_episodes_split_over_two_devices_give_the_same_returns(runs):
    e2, e1 = runs.report["eval2"], runs.report["eval1"]
    # 6 episodes at most 4 at a time: 2 calls of 4 (the second padded), split 2 + 2 over the devices.
    assert [c["episodes"] for c in e2["calls"]] == [4, 4]
    for c in e2["calls"]:
        assert c["devices"] == 2 and c["keys"] == "P('data',)" and c["inputs"] == ["P('data',)"]
        assert c["stats"] == ["P()"]
    assert all(c["devices"] == 1 for c in e1["calls"])
    assert runs.arrays["eval2"].shape == (6, 3)
    np.testing.assert_allclose(runs.arrays["eval2"], runs.arrays["eval1"], rtol=1e-6, atol=1e-5)


def test_two_device_checkpoints_restore_and_resume_on_one_device(runs, tmp_path, monkeypatch):
    assert jax.device_count() == 1
    run2 = runs.root / "out" / "run2"
    model = pipeline.load_model(run2 / "model")  # saved from 2 devices, restored onto this one
    assert {len(x.sharding.device_set) for x in jax.tree.leaves(model.params)} == {1}
    p2 = {k: v for k, v in runs.arrays.items() if k.startswith("p2")}
    _assert_trees_close(p2, flatten(model.params, "p2"), rtol=0, atol=0)

    # Resuming the finished 2-device run here restores every stage's TrainState from its checkpoint.
    resumed_dir = tmp_path / "resumed"
    shutil.copytree(run2, resumed_dir, ignore=shutil.ignore_patterns("model"))
    restored, real_run_stage = {}, pipeline._run_stage

    def spy(name, *args):
        state = real_run_stage(name, *args)
        restored[name] = state
        return state

    monkeypatch.setattr(pipeline, "_run_stage", spy)
    lines = []
    out = pipeline.train_copdt(tiny_cfg(), runs.files, resumed_dir, resume=True, progress=False, report=lines.append)
    assert sum("finished earlier" in s for s in lines) == 3, lines
    for name, state in restored.items():
        assert {len(x.sharding.device_set) for x in jax.tree.leaves(state)} == {1}
        saved = {k: v for k, v in runs.arrays.items() if k.startswith(name + ".")}
        _assert_trees_close(saved, flatten(state, name), rtol=0, atol=0)
    _assert_trees_close(p2, flatten(pipeline.load_model(out).params, "p2"), rtol=0, atol=0)


def test_mesh_and_distributed_argument_errors():
    assert sharding.make_mesh().shape == {"data": jax.device_count()}
    assert sharding.make_mesh(1).devices.size == 1
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="positive integer"):
            sharding.make_mesh(bad)
    with pytest.raises(ValueError, match=f"only {jax.device_count()} are visible"):
        sharding.make_mesh(jax.device_count() + 1)

    assert sharding.initialize_distributed(None, None, None) is False  # single process: nothing to do
    assert sharding.validate_distributed_args("10.0.0.1:1234", 4, 3)
    assert sharding.validate_distributed_args("[::1]:1234", 1, 0)
    cases = [(("localhost:1234", 2, 2), r"process_id must be in 0\.\.1 for 2 processes, got 2"),
             (("localhost:1234", 2, -1), r"process_id must be in 0\.\.1"),
             (("localhost:1234", 0, 0), "num_processes must be at least 1"),
             (("localhost:1234", None, 0), "missing: num_processes"),
             ((None, 2, 0), "missing: coordinator"),
             (("localhost", 2, 0), "not HOST:PORT"),
             (("localhost:99999", 2, 0), "not HOST:PORT"),
             (("localhost:1234", 2.0, 0), "num_processes must be an integer")]
    for args, match in cases:
        with pytest.raises(ValueError, match=match):
            sharding.initialize_distributed(*args)


def test_cli_device_arguments(tmp_path, capsys):
    base = ["--no-compile-cache", "train", "--data", str(tmp_path), "--out", str(tmp_path / "run")]
    assert cli.main(base + ["--coordinator", "localhost:1234", "--num-processes", "2", "--process-id", "2"]) == 2
    assert "process_id must be in 0..1" in capsys.readouterr().err
    assert cli.main(base + ["--coordinator", "localhost:1234", "--num-processes", "2"]) == 2
    assert "missing: process_id" in capsys.readouterr().err
    assert cli.main(base + ["--devices", str(jax.device_count() + 1)]) == 2
    assert "are visible" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(base + ["--devices", "0"])
    assert "must be a positive integer" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
    for command in (["eval", "m"], ["sweep", "m"], ["demo"]):
        args = cli.build_parser().parse_args(command + ["--devices", "2", "--coordinator", "h:1",
                                                        "--num-processes", "2", "--process-id", "1"])
        assert (args.devices, args.coordinator, args.num_processes, args.process_id) == (2, "h:1", 2, 1)


def test_chunk_sizes_are_multiples_of_the_device_count():
    assert chunk_size(6, 4, 2) == 4
    assert chunk_size(5, 4096, 2) == 6  # padded up
    assert chunk_size(4, 3, 2) == 2  # down, to stay within max_parallel
    assert chunk_size(3, 1, 2) == 2  # at least one episode per device
    assert chunk_size(7, 3, 1) == 3
    with pytest.raises(ValueError, match="max_parallel"):
        chunk_size(4, 0, 2)
