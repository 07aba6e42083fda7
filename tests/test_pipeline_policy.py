"""End-to-end training on small synthetic data: overfitting, resume == uninterrupted, NaN stop, model
save -> load gives identical deployment outputs, and the deployment step under vmap equals a loop."""

import dataclasses
import os

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from copdt_jax import config as C
from copdt_jax.checkpoint import Checkpointer
from copdt_jax.policy import EpisodeInput, make_policy
from tiny_pretrained import TASKS, tiny_cfg  # noqa: F401  (also imported from here by other tests)
from train import pipeline


def _log(out, stage):
    import csv
    return list(csv.DictReader(open(out / "logs" / f"{stage}.csv")))


def test_losses_fall_and_logs_written(tiny_trained):
    out, model = tiny_trained
    for stage, key in (("codecs", "codec_loss"), ("prompt", "prompt_loss"), ("policy", "nll")):
        rows = _log(out, stage)
        first, last = float(rows[0][key]), float(rows[-1][key])
        assert last < first, (stage, first, last)
    # The DT's action NLL on this data falls well below the initial value (Eq. 12 overfits small data).
    assert float(_log(out, "policy")[-1]["nll"]) < float(_log(out, "policy")[0]["nll"]) - 0.5
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(out / "logs" / "tb"))
    assert [t.task for t in model.tasks] == ["A1", "A2", "B1"]


def _episode(model, task):
    m = model.task_index(task)
    return EpisodeInput(budget=jnp.float32(10.0), env=model.deploy["task_env"][m],
                        reward_scale=model.deploy["reward_scale"][m],
                        prompt=jax.tree.map(lambda x: x[m], model.deploy["prompts"]), target_return=jnp.float32(30.0))


def _rollout_actions(model, params, ep, keys, obs_seq, costs):
    init, act = make_policy(model.networks, model.config, model.deploy["obs_mask"], model.deploy["act_mask"])
    act = jax.jit(act)
    state = jax.jit(init)(params, ep, keys[0])
    out = []
    for t in range(obs_seq.shape[0]):
        a, state = act(params, state, obs_seq[t], costs[t], keys[t])
        out.append(np.asarray(a))
    return np.stack(out), state


def test_act_under_vmap_equals_python_loop(tiny_trained):
    _, model = tiny_trained
    init, act = make_policy(model.networks, model.config, model.deploy["obs_mask"], model.deploy["act_mask"])
    n, t_len = 3, 7
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.normal(size=(n, t_len, 6)), jnp.float32)
    costs = jnp.asarray(rng.integers(0, 2, size=(n, t_len)), jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(0), n * t_len).reshape(n, t_len, -1)
    eps = [_episode(model, t) for t in ("A1", "A2", "A1")]
    batched_eps = jax.tree.map(lambda *x: jnp.stack(x), *eps)
    states = jax.vmap(init, in_axes=(None, 0, 0))(model.params, batched_eps, keys[:, 0])
    vact = jax.jit(jax.vmap(act, in_axes=(None, 0, 0, 0, 0)))
    batched = []
    for t in range(t_len):
        a, states = vact(model.params, states, obs[:, t], costs[:, t], keys[:, t])
        batched.append(np.asarray(a))
    batched = np.stack(batched, 1)
    for i in range(n):
        loop, _ = _rollout_actions(model, model.params, eps[i], keys[i], obs[i], costs[i])
        np.testing.assert_allclose(batched[i], loop, rtol=1e-5, atol=1e-6)
    assert np.all(np.abs(batched) <= 1.0)
    # CTG bookkeeping: C_t = budget - sum of the earlier steps' costs (`last_cost` at step t is c_{t-1};
    # the one passed at t = 0 is ignored).
    np.testing.assert_allclose(np.asarray(states.cost_to_go), 10.0 - np.asarray(costs[:, 1:].sum(1)))


def test_rtg_token_clipped_to_data_support(tiny_trained):
    """A q_phi pushed far off (output bias + 1e3) yields RTG tokens equal to the data's highest token at each
    timestep (stored in the model); with clip_rtg_to_support off the token is the raw, huge quantile."""
    _, model = tiny_trained
    low, high = model.deploy["rtg_low"], model.deploy["rtg_high"]
    chex.assert_shape((low, high), (3, model.config.dt.max_timestep + 1))
    assert np.all(np.asarray(low) <= np.asarray(high))
    params = jax.tree.map(lambda x: x, model.params)
    mlp = params["cprtg"]["mlp"]
    last = max(mlp, key=lambda name: int(name.split("_")[-1]))
    mlp[last]["bias"] = mlp[last]["bias"] + 1e3
    m = model.task_index("A2")
    ep = _episode(model, "A2").replace(rtg_low=low[m], rtg_high=high[m])
    t_len = 4
    obs, costs = jnp.zeros((t_len, 6)), jnp.zeros(t_len)
    keys = jax.random.split(jax.random.PRNGKey(3), t_len)
    _, state = _rollout_actions(model, params, ep, keys, obs, costs)
    n = min(t_len, model.config.dt.context_len)  # the context holds the newest n tokens, newest last
    np.testing.assert_allclose(np.asarray(state.rtg[-n:]), np.asarray(high[m, t_len - n:t_len]), rtol=1e-6)
    unclipped = dataclasses.replace(model, config=model.config.replace(
        deploy=dataclasses.replace(model.config.deploy, clip_rtg_to_support=False)))
    _, state = _rollout_actions(unclipped, params, ep, keys, obs, costs)
    assert np.all(np.asarray(state.rtg[-n:]) > 100.0)


def test_model_save_restore_gives_identical_actions(tiny_trained, tmp_path):
    out, model = tiny_trained
    again = pipeline.load_model(out / "model")
    ep = _episode(model, "B1")
    keys = jax.random.split(jax.random.PRNGKey(1), 5)
    obs = jnp.asarray(np.random.default_rng(1).normal(size=(5, 4)), jnp.float32)
    a1, _ = _rollout_actions(model, model.params, ep, keys, obs, jnp.zeros(5))
    a2, _ = _rollout_actions(again, again.params, _episode(again, "B1"), keys, obs, jnp.zeros(5))
    np.testing.assert_array_equal(a1, a2)
    # B1 has 3 real action columns out of 3; A-tasks' padded 3rd action column must stay exactly 0.
    a3, _ = _rollout_actions(model, model.params, _episode(model, "A1"), keys, jnp.zeros((5, 6)), jnp.zeros(5))
    assert np.all(a3[:, 2] == 0.0)


def test_resume_equals_uninterrupted(tiny_data_files, tiny_trained, tmp_path, monkeypatch):
    cfg = tiny_cfg()  # the configuration of `tiny_trained`, the uninterrupted reference
    _, ref = tiny_trained

    calls = {"n": 0}
    real_log = pipeline._Logger.log

    def crashing_log(self, stage, step, metrics):
        real_log(self, stage, step, metrics)
        if stage == "policy":
            calls["n"] += 1
            if calls["n"] == 2:
                raise KeyboardInterrupt("simulated kill")

    monkeypatch.setattr(pipeline._Logger, "log", crashing_log)
    with pytest.raises(KeyboardInterrupt):
        pipeline.train_copdt(cfg, tiny_data_files, tmp_path / "run", progress=False, report=lambda s: None,
                             checkpoint_every=1)
    monkeypatch.setattr(pipeline._Logger, "log", real_log)
    assert Checkpointer(tmp_path / "run" / "checkpoints" / "policy").latest_step() == 50
    with pytest.raises(FileExistsError, match="resume"):
        pipeline.train_copdt(cfg, tiny_data_files, tmp_path / "run", progress=False, report=lambda s: None)
    resumed = pipeline.load_model(pipeline.train_copdt(cfg, tiny_data_files, tmp_path / "run", resume=True,
                                                       progress=False, report=lambda s: None))
    for a, b in zip(jax.tree.leaves(ref.params), jax.tree.leaves(resumed.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)


def test_nonfinite_loss_stops_with_clear_error(tiny_data_files, tmp_path):
    cfg = tiny_cfg(steps=100)
    cfg = cfg.replace(prompt=dataclasses.replace(cfg.prompt, optim=C.OptimConfig(learning_rate=float("nan"))))
    with pytest.raises(pipeline.TrainingDiverged, match="prompt"):
        pipeline.train_copdt(cfg, tiny_data_files, tmp_path / "run", progress=False, report=lambda s: None)
    # The finished codec stage's checkpoint is intact and no model was written.
    assert Checkpointer(tmp_path / "run" / "checkpoints" / "codecs").latest_step() == 100
    assert not (tmp_path / "run" / "model").exists()


def test_prompt_cdt_variant_trains_and_reads_its_segment(tiny_data_files, tmp_path):
    """Prompt-CDT (prompt mode "segment"): no prompt stage; the DT learns with a K-step prompt segment as prefix
    tokens; deployment under vmap equals a loop, and the action depends on the segment."""
    cfg = C.variant(tiny_cfg(steps=60), "prompt_cdt")
    assert cfg.prompt.mode == "segment" and cfg.cprtg.mode == "fixed"
    model = pipeline.load_model(pipeline.train_copdt(cfg, tiny_data_files, tmp_path / "run", progress=False,
                                                     report=lambda s: None))
    assert not (tmp_path / "run" / "checkpoints" / "prompt").exists() and model.params["prompt_encoder"] == {}
    nll = [float(r["nll"]) for r in _log(tmp_path / "run", "policy")]
    assert nll[-1] < nll[0] - 0.5
    init, act = make_policy(model.networks, model.config, model.deploy["obs_mask"], model.deploy["act_mask"])
    eps = [_episode(model, t) for t in ("A1", "B1")]
    state = init(model.params, eps[0], jax.random.PRNGKey(0))
    chex.assert_shape(state.z.obs, (cfg.dt.context_len, 6))
    rng = np.random.default_rng(1)
    obs = jnp.asarray(rng.normal(size=(2, 4, 6)), jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(2), 8).reshape(2, 4, -1)
    costs = jnp.zeros((2, 4))
    states = jax.vmap(init, in_axes=(None, 0, 0))(model.params, jax.tree.map(lambda *x: jnp.stack(x), *eps),
                                                  keys[:, 0])
    vact = jax.jit(jax.vmap(act, in_axes=(None, 0, 0, 0, 0)))
    for t in range(4):
        a, states = vact(model.params, states, obs[:, t], costs[:, t], keys[:, t])
    for i in range(2):
        loop, _ = _rollout_actions(model, model.params, eps[i], keys[i], obs[i], costs[i])
        np.testing.assert_allclose(np.asarray(a[i]), loop[-1], rtol=1e-5, atol=1e-6)
    # the same observations with another task's prompt segment (same environment A) give another action
    other = eps[0].replace(prompt=jax.tree.map(lambda x: x[model.task_index("A2")], model.deploy["prompts"]))
    a1, _ = _rollout_actions(model, model.params, eps[0], keys[0], obs[0], costs[0])
    a2, _ = _rollout_actions(model, model.params, other, keys[0], obs[0], costs[0])
    assert np.abs(a1 - a2).max() > 1e-4
