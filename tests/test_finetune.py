"""Few-shot transfer (train.finetune): FFT / LoRA / scratch on a new task of a pretrained model's environment."""

import json
import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from copdt_jax import dsrl_io, lora
from copdt_jax.policy import make_policy
from copdt_jax.synthetic import synthetic_task
from test_pipeline_policy import _episode, _log
from train import finetune, pipeline

QUIET = dict(progress=False, report=lambda s: None)


@pytest.fixture(scope="module")
def base(tiny_trained, tmp_path_factory):
    """The pretrained tiny model of the pipeline tests (conftest), and a new task of its environment A."""
    out, pre = tiny_trained
    const, data = synthetic_task(7, "A3", "A", 6, 2, 40, 24)
    new = dsrl_io.write_dataset(tmp_path_factory.mktemp("new") / "A3.hdf5", data, const)
    budget = float(np.median(dsrl_io.episode_returns(data)[1]))
    return out / "model", pre, new, budget


@pytest.fixture(scope="module")
def tuned(base, tmp_path_factory):
    model_dir, _, new, budget = base
    out = {}
    for method in ("fft", "lora"):
        run = tmp_path_factory.mktemp(method)
        out[method] = (run, pipeline.load_model(finetune.finetune_copdt(
            model_dir, new, run, method=method, lora_cfg=lora.LoRAConfig(rank=2), steps=100, experts=6,
            expert_budget=budget, **QUIET)))
    return out


def _flat(tree):
    return {"/".join(p): np.asarray(v) for p, v in traverse_util.flatten_dict(tree).items()}


def test_transfer_data_are_the_best_trajectories_under_the_budget(base, tuned):
    _, _, new, budget = base
    data, _ = dsrl_io.read_dataset(new)
    rewards, costs = dsrl_io.episode_returns(data)
    ok = np.flatnonzero(costs <= budget)
    expected = sorted(ok[np.argsort(-rewards[ok])[:6]].tolist())
    for method in ("fft", "lora"):
        run, model = tuned[method]
        record = json.loads((run / "finetune.json").read_text())
        assert record["trajectories"] == expected and record["method"] == method
        written, const = dsrl_io.read_dataset(run / "transfer_data" / new.name)
        np.testing.assert_allclose(dsrl_io.episode_returns(written)[0], rewards[expected], rtol=1e-5)
        assert [t.task for t in model.tasks] == ["A3"] and const.rmax == dsrl_io.read_dataset(new)[1].rmax


def test_fine_tuning_fits_the_new_task_and_keeps_the_layout(base, tuned):
    _, pre, _, _ = base
    for method in ("fft", "lora"):
        run, model = tuned[method]
        rows = _log(run, "policy")
        assert float(rows[-1]["nll"]) < float(rows[0]["nll"]), method
        assert model.env_names == pre.env_names and model.env_layout == pre.env_layout
        assert int(model.deploy["task_env"][0]) == pre.env_names.index("A")
        # the pretrained codecs and prompt encoder are used as they are
        for part in ("codecs", "prompt_encoder"):
            for k, v in _flat(pre.params[part]).items():
                np.testing.assert_array_equal(_flat(model.params[part])[k], v)
        init, act = make_policy(model.networks, model.config, model.deploy["obs_mask"], model.deploy["act_mask"])
        ep = _episode(model, "A3")
        state = init(model.params, ep, jax.random.PRNGKey(0))
        a, _ = act(model.params, state, jnp.ones(6), jnp.float32(0.0), jax.random.PRNGKey(1))
        assert np.all(np.isfinite(np.asarray(a))) and np.all(np.asarray(a)[2:] == 0.0)


def test_lora_changes_only_targeted_kernels_by_rank_r(base, tuned):
    _, pre, _, _ = base
    run, model = tuned["lora"]
    record = json.loads((run / "finetune.json").read_text())
    assert 0 < record["trainable_parameters"] < record["policy_parameters"] / 2
    before = _flat({"dt": pre.params["dt"], "cprtg": pre.params["cprtg"]})
    after = _flat({"dt": model.params["dt"], "cprtg": model.params["cprtg"]})

    target = re.compile(lora.DEFAULT_TARGETS)
    changed = 0
    for k, w in before.items():
        if target.fullmatch(k):
            delta = after[k] - w
            changed += bool(np.abs(delta).max() > 0)
            sv = np.linalg.svd(delta, compute_uv=False)  # rank <= r = 2, up to float32 rounding of W + delta
            assert sv[0] > 0 and (len(sv) <= 2 or sv[2] < 1e-3 * sv[0]), (k, sv[:4])
        else:
            np.testing.assert_array_equal(after[k], w, err_msg=k)
    assert changed == 6
    # FFT moves the untargeted DT parameters too
    fft = _flat({"dt": tuned["fft"][1].params["dt"]})
    assert np.abs(fft["dt/state_embed/kernel"] - before["dt/state_embed/kernel"]).max() > 0


def test_scratch_trains_every_stage_on_the_transfer_data(base, tmp_path):
    model_dir, _, new, budget = base
    model = pipeline.load_model(finetune.finetune_copdt(model_dir, new, tmp_path / "run", method="scratch", steps=50,
                                                        experts=6, expert_budget=budget, **QUIET))
    assert [t.task for t in model.tasks] == ["A3"] and model.env_names == ("A",)
    for stage in ("codecs", "prompt", "policy"):
        assert (tmp_path / "run" / "checkpoints" / stage).exists()


def test_bad_inputs_are_refused_and_nothing_is_overwritten(base, tuned, tmp_path):
    model_dir, _, new, budget = base
    const, data = synthetic_task(3, "C1", "C", 5, 2, 40, 8)
    other = dsrl_io.write_dataset(tmp_path / "C1.hdf5", data, const)
    with pytest.raises(ValueError, match="environment 'C'"):
        finetune.finetune_copdt(model_dir, other, tmp_path / "c", **QUIET)
    assert not (tmp_path / "c").exists()
    with pytest.raises(ValueError, match="cost return <= -1"):
        finetune.finetune_copdt(model_dir, new, tmp_path / "d", expert_budget=-1.0, **QUIET)
    run, _ = tuned["lora"]
    stamp = (run / "finetune.json").read_bytes()
    with pytest.raises(FileExistsError, match="resume"):
        finetune.finetune_copdt(model_dir, new, run, **QUIET)
    assert (run / "finetune.json").read_bytes() == stamp
    with pytest.raises(ValueError, match="method"):
        finetune.finetune_copdt(model_dir, new, tmp_path / "e", method="adapter", **QUIET)


def test_cli_finetune(base, tiny_data_files, tmp_path, capsys):
    from train import cli

    model_dir, _, new, budget = base
    args = ["--no-compile-cache", "finetune", str(model_dir), "--data", str(new), "--rank", "2", "--steps", "50",
            "--experts", "6", "--expert-budget", str(max(budget, 1.0)), "--no-progress"]
    assert cli.main(args + ["--out", str(tmp_path / "run")]) == 0
    assert (tmp_path / "run" / "model").is_dir()
    assert json.loads((tmp_path / "run" / "finetune.json").read_text())["lora"]["rank"] == 2
    assert cli.main(args + ["--out", str(tmp_path / "run")]) == 2  # not empty, no --resume
    assert "already holds a run" in capsys.readouterr().err
    several = pathlib.Path(tiny_data_files[0]).parent  # the pretraining data: three files
    assert cli.main(args[:3] + ["--data", str(several), "--out", str(tmp_path / "x")]) == 2
    assert "one dataset file" in capsys.readouterr().err
