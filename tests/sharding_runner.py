"""The 2-device half of tests/test_sharding.py, run in a subprocess (the pytest process has one device).

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python tests/sharding_runner.py DATA_DIR OUT_DIR

Trains every CoPDT stage (a few scanned updates each) with `train_copdt` on a 2-device mesh, evaluates
the model with its episodes split over the 2 devices and on a 1-device mesh, and writes
  OUT_DIR/run2/             the run (checkpoints and model; the 1-device test process restores them)
  OUT_DIR/arrays.npz        the model's params ("p2<path>"), each stage's final TrainState as checkpointed
                            ("<stage><path>"), evaluation results [episodes, (return, cost, length)]
                            ("eval2", "eval1")
  OUT_DIR/report.json       device count, the shardings seen, error messages, the run's log lines
The test process (one device) trains the same configuration as its reference and makes the assertions;
nothing is pickled (np.load(allow_pickle=False) reads the arrays).
"""

from __future__ import annotations

import dataclasses
import glob
import json
import os
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
for p in (str(ROOT), str(ROOT / "tests")):
    if p not in sys.path:
        sys.path.insert(0, p)

import jax  # noqa: E402

from copdt_jax import config as C  # noqa: E402

# Two tasks of one environment with the toy env's sizes (obs 2, act 2), so the trained model can be
# deployed on tests/_toy_env.py's ToyCost env: (task, env group, obs_dim, act_dim).
TASKS = [("ToyCost", "ToyCost", 2, 2), ("ToyCostB", "ToyCost", 2, 2)]
EPISODE_LENGTH, N_TRAJ = 16, 12
STEPS, UPDATES_PER_CALL = 4, 2  # two host calls (and checkpoints) per stage


def tiny_cfg() -> C.CoPDTConfig:
    """Small enough to compile quickly on a CPU; batch sizes even (they are split over 2 devices)."""
    opt = C.OptimConfig(learning_rate=1e-3, warmup_steps=2)
    return C.CoPDTConfig(
        codec=C.CodecConfig(state_dim=4, action_dim=2, hidden=(16,), steps=STEPS, batch_size=8, optim=opt),
        prompt=C.PromptConfig(z_dim=4, encoder_hidden=(16,), decoder_hidden=(16,), prompt_len=8,
                              prompts_per_task=2, steps=STEPS, batch_size=4, optim=opt),
        cprtg=C.CPRTGConfig(state_head_dim=4, state_head_hidden=(8,), hidden=(16,)),
        dt=C.DTConfig(embed_dim=16, num_layers=1, num_heads=2, context_len=4, state_head_dim=4,
                      state_head_hidden=(8,), action_head_dim=4, action_head_hidden=(8,), action_out_hidden=(8,),
                      max_timestep=EPISODE_LENGTH + 4, steps=STEPS, batch_size=4, optim=opt),
        deploy=C.DeployConfig(num_rtg_samples=8),
        updates_per_call=UPDATES_PER_CALL)


def write_data(directory) -> list[str]:
    """The tasks' synthetic DSRL files in `directory` (called by the test process)."""
    from tiny_pretrained import write_data as write_synthetic
    return write_synthetic(directory, TASKS, EPISODE_LENGTH, N_TRAJ)


def flatten(tree, prefix: str) -> dict:
    import numpy as np

    return {f"{prefix}{jax.tree_util.keystr(path)}": np.asarray(x)
            for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _shardings(tree) -> dict:
    leaves = jax.tree.leaves(tree)
    return {"specs": sorted({str(x.sharding.spec) for x in leaves}),
            "fully_replicated": all(x.sharding.is_fully_replicated for x in leaves),
            "num_devices": sorted({len(x.sharding.device_set) for x in leaves})}


def main(argv) -> int:
    import time

    import numpy as np

    import envs
    from _toy_env import toy_spec
    from copdt_jax import sharding
    from eval import evaluator
    from train import pipeline

    data_dir, out = pathlib.Path(argv[0]), pathlib.Path(argv[1])
    files = sorted(glob.glob(str(data_dir / "*.hdf5")))
    report = {"device_count": jax.device_count()}
    mesh2, mesh1 = sharding.make_mesh(), sharding.make_mesh(1)
    cfg = tiny_cfg()
    quiet = dict(progress=False, report=lambda s: None)

    # A per-task batch that does not split over the devices is refused before any work, naming the field.
    bad = cfg.replace(dt=dataclasses.replace(cfg.dt, batch_size=3))
    try:
        pipeline.train_copdt(bad, files, out / "bad", mesh=mesh2, **quiet)
        report["indivisible_error"] = None
    except ValueError as e:
        report["indivisible_error"] = str(e)

    # What the stages look like on 2 devices: the state after training (as last checkpointed), the sampled
    # batch, the compiled update of the codec stage.
    seen, states, real_run_stage = {}, {}, pipeline._run_stage

    def spy(name, stage, params, frozen, bank, key, *rest):
        state = real_run_stage(name, stage, params, frozen, bank, key, *rest)
        mesh = rest[-1]
        frozen, bank, key = sharding.replicate((frozen, bank, key), mesh)
        batch = jax.jit(stage.sample)(bank, key)
        seen[name] = {"mesh_devices": sharding.device_count(mesh), "state": _shardings(state),
                      "batch": {jax.tree_util.keystr(p): str(x.sharding.spec)
                                for p, x in jax.tree_util.tree_flatten_with_path(batch)[0]}}
        if name == "codecs":
            hlo = stage.run.lower(state, frozen, bank, key).compile().as_text()
            seen[name]["all_reduce_in_hlo"] = "all-reduce" in hlo
        states[name] = state
        return state

    pipeline._run_stage = spy
    log2 = []
    model2_dir = pipeline.train_copdt(cfg, files, out / "run2", mesh=mesh2, progress=False, report=log2.append,
                                      checkpoint_every=1)
    pipeline._run_stage = real_run_stage
    report["stages"], report["log2"] = seen, log2
    model2 = pipeline.load_model(model2_dir, mesh=mesh2)
    report["model2_params"] = _shardings(model2.params)
    arrays = flatten(model2.params, "p2")
    for name, state in states.items():
        arrays.update(flatten(state, name))

    # Evaluation on the toy env: 2 budgets x 3 episodes = 6 episodes, at most 4 at a time (2 chunks, the
    # second padded), split over 2 devices vs run on 1.
    envs.register(toy_spec(episode_length=EPISODE_LENGTH))
    opts = evaluator.EvalOptions(budgets=(2.0, 8.0), episodes=3, seeds=(0,), tasks=("ToyCost",), max_parallel=4)
    real_chunks, calls = evaluator.run_in_chunks, []

    def spy_chunks(rollout, params, inputs, keys, max_parallel, mesh=None):
        def recording(p, i, k):
            stats = rollout(p, i, k)
            calls.append({"episodes": int(k.shape[0]), "keys": str(k.sharding.spec),
                          "inputs": sorted({str(x.sharding.spec) for x in jax.tree.leaves(i)}),
                          "devices": len(k.sharding.device_set),
                          "stats": sorted({str(x.sharding.spec) for x in jax.tree.leaves(stats)})})
            return stats
        return real_chunks(recording, params, inputs, keys, max_parallel, mesh=mesh)

    evaluator.run_in_chunks = spy_chunks
    for tag, mesh in (("eval2", mesh2), ("eval1", mesh1)):
        t0, calls[:] = time.perf_counter(), []
        rows = evaluator.evaluate(model2, opts, report_fn=lambda s: None, mesh=mesh)
        report[tag] = {"seconds": time.perf_counter() - t0, "calls": list(calls)}
        arrays[tag] = np.array([(r["reward_return"], r["cost_return"], r["length"]) for r in rows], np.float64)
    evaluator.run_in_chunks = real_chunks

    np.savez(out / "arrays.npz", **arrays)
    (out / "report.json").write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    cache = os.environ.get("COPDT_JAX_CACHE", str(ROOT / ".jax_cache"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    raise SystemExit(main(sys.argv[1:]))
