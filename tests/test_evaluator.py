"""The batched evaluator against a plain sequential Python rollout (same policy, same seeds): returns stop
at the first done (the reference loop breaks there), fresh initial states per episode, chunking, errors.

The task is the toy of tests/_toy_env.py, registered under its own name, with random terminations: what is
tested does not depend on the physics, and an MJX task would spend minutes of the suite compiling its step
twice (the evaluator's graph and the reference loop's); an MJX task (SwimmerVelocityV1) runs in the
evaluator in tests/test_cli.py and tests/test_device_scripts.py."""


import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from copdt_jax import compiled_code
from copdt_jax.dataset import build_bank
from copdt_jax.networks import init_params, make_copdt_networks
from copdt_jax.policy import EpisodeInput, make_policy
from copdt_jax.synthetic import synthetic_task
from eval import evaluator
from tests._toy_env import toy_spec
from tests.test_pipeline_policy import tiny_cfg
from train import pipeline

TASK, LENGTH = "ToyEvalTerminating", 50


@pytest.fixture(scope="module")
def toy_task():
    """TASK in the registry: the toy env, ending an episode with probability 0.05 a step."""
    envs.register(toy_spec(episode_length=LENGTH, terminate_above=0.9, name=TASK))
    return TASK


@pytest.fixture(scope="module")
def model(tmp_path_factory, toy_task):
    spec = envs.spec(TASK)
    const, data = synthetic_task(0, TASK, spec.env_group, spec.observation_size, spec.action_size, 50, 6)
    bank, info = build_bank([(const, data)])
    cfg = tiny_cfg()
    nets = make_copdt_networks(cfg, 1, info.obs_dim, info.act_dim)
    params = init_params(nets, jax.random.PRNGKey(3))
    # Scale the action head up so the untrained policy acts strongly (saturated actions).
    params["dt"]["action_out"] = jax.tree.map(lambda x: 30.0 * x, params["dt"]["action_out"])
    d = tmp_path_factory.mktemp("model")
    return pipeline.load_model(pipeline.save_model(d / "model", cfg, nets, params, bank, info))


def sequential_returns(model, budgets, seeds, episodes):
    """Plain Python loop over episodes and steps, reproducing the evaluator's key layout."""
    env = envs.make(TASK)
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    init, act = make_policy(model.networks, model.config, model.deploy["obs_mask"], model.deploy["act_mask"])
    init, act = jax.jit(init), jax.jit(act)
    prompt = jax.tree.map(lambda x: x[0], model.deploy["prompts"])
    out = []
    for bi, b in enumerate(budgets):
        for s in seeds:
            for e in range(episodes):
                key = jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(s), 0), bi), e)
                key_reset, key_init, key_steps = jax.random.split(key, 3)
                state = reset(key_reset)
                ep = EpisodeInput(budget=jnp.float32(b), env=model.deploy["task_env"][0],
                                  reward_scale=model.deploy["reward_scale"][0], prompt=prompt,
                                  target_return=jnp.float32(0.0))
                ps = init(model.params, ep, key_init)
                ret = cost = 0.0
                n, last_cost = 0, jnp.float32(0.0)
                for key_t in jax.random.split(key_steps, LENGTH):
                    a, ps = act(model.params, ps, state.obs, last_cost, key_t)
                    state = step(state, a[: env.action_size])
                    ret += float(state.reward)
                    cost += float(state.info["cost"])
                    last_cost = state.info["cost"]
                    n += 1
                    if float(state.done):
                        break
                out.append((ret, cost, n))
    return np.array(out)


@pytest.mark.parametrize("env_batching", ["vmap", pytest.param("sequential", marks=pytest.mark.slow)])
def test_batched_evaluator_equals_sequential_rollout(model, env_batching):
    # 4 episodes run 3 at a time: two chunks, the second padded (chunking must not change results).
    # env_batching "sequential": the env rows run one after another inside the graph (SequentialBatchWrapper).
    budgets, seeds, episodes = (5.0, 20.0), (0,), 2
    opts = evaluator.EvalOptions(budgets=budgets, seeds=seeds, episodes=episodes, episode_length=LENGTH, max_parallel=3,
                                 env_batching=env_batching)
    rows = evaluator.evaluate(model, opts, report_fn=lambda s: None)
    batched = np.array([(r["reward_return"], r["cost_return"], r["length"]) for r in rows])
    ref = sequential_returns(model, budgets, seeds, episodes)
    np.testing.assert_allclose(batched, ref, rtol=2e-4, atol=2e-4)
    lengths = batched[:, 2]
    assert lengths.min() < LENGTH, "expected some episodes to terminate early (first-done masking is tested)"
    # Fresh random initial state per episode: no two episodes have identical returns.
    assert len(np.unique(np.round(batched[:, 0], 6))) == len(batched)
    assert {r["budget"] for r in rows} == set(budgets)


def _deployment_steps(model, cfg, episode_input, obs, last_cost):
    """A jitted fn of b: the deployment step (config `cfg`) scanned over `obs` from `episode_input(b)`, the
    per-step cost fixed at `last_cost`; returns (actions, RTG tokens) per step."""
    init, act = make_policy(model.networks, cfg, model.deploy["obs_mask"], model.deploy["act_mask"])

    def run(b):
        def step(state, o):
            a, state = act(model.params, state, o, jnp.float32(last_cost), jax.random.PRNGKey(2))
            return state, (a, state.rtg[-1])
        return jax.lax.scan(step, init(model.params, episode_input(b), jax.random.PRNGKey(0)), obs)[1]
    return jax.jit(run)


def test_beta_sweep_compiles_once_and_each_beta_is_the_configured_one(model):
    # beta_end reaches the rollout as an input: after one evaluation (the options of the test above, so the
    # rollout is already compiled), other beta_ends compile nothing.
    opts = evaluator.EvalOptions(budgets=(5.0, 20.0), seeds=(0,), episodes=2, episode_length=LENGTH, max_parallel=3)
    evaluator.evaluate(model, opts, report_fn=lambda s: None)
    compiles = []
    listener = lambda event, duration, fun_name="", **kw: (
        compiles.append(fun_name) if event == "/jax/core/compile/backend_compile_duration" else None)
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        rows = {b: evaluator.evaluate(model, dataclasses.replace(opts, beta_end=b), report_fn=lambda s: None)
                for b in (0.05, 0.95)}
        assert compiles == []  # the same shapes: nothing at all compiles again
        together = evaluator.evaluate(model, opts, report_fn=lambda s: None, beta_ends=(0.05, 0.95))
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    # Twice the episodes: only host-side helpers of the new length compile, not the rollout (jit(episode)).
    assert not [f for f in compiles if "episode" in f], compiles
    assert all(r["beta_end"] == b for b, rs in rows.items() for r in rs)
    # Both beta_ends in the same batches (the sweep's way) give each one's own evaluation, row for row.
    apart = rows[0.05] + rows[0.95]
    assert [{k: r[k] for k in ("budget", "seed", "episode", "beta_end")} for r in together] == \
        [{k: r[k] for k in ("budget", "seed", "episode", "beta_end")} for r in apart]
    np.testing.assert_allclose([[r["reward_return"], r["cost_return"], r["length"]] for r in together],
                               [[r["reward_return"], r["cost_return"], r["length"]] for r in apart], rtol=1e-6, atol=1e-6)
    # The deployment step with beta_end as an episode input equals the one with beta_end in its config (a
    # constant of the graph): the same RTG tokens (the beta_t-quantiles, Eq. 10) and actions, step by step.
    # (The returns above cannot show it: the scaled-up action head saturates the actions.)
    obs = jax.random.normal(jax.random.PRNGKey(1), (6, envs.spec(TASK).observation_size))
    ep = lambda b: EpisodeInput(budget=jnp.float32(20.0), env=model.deploy["task_env"][0],
                                reward_scale=model.deploy["reward_scale"][0],
                                prompt=jax.tree.map(lambda x: x[0], model.deploy["prompts"]),
                                target_return=jnp.float32(0.0), beta_end=b)

    tokens = lambda cfg: _deployment_steps(model, cfg, ep, obs, last_cost=1.0)

    static = {b: tokens(model.config.replace(deploy=dataclasses.replace(model.config.deploy, beta_end=b)))(None)
              for b in (0.05, 0.95)}
    traced = tokens(model.config)
    for b in (0.05, 0.95):
        jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-6), traced(jnp.float32(b)),
                     static[b])
    assert not np.allclose(static[0.05][1], static[0.95][1]), "beta_end did not change the RTG tokens"


def test_beta_start_is_the_quantile_level_until_cost_is_incurred(model):
    """With no cost yet (C_t = C_1) Eq. 10's linear schedule is at beta_start: beta_start = beta_end = b gives
    the constant schedule at b (W/o CD) step for step, and on the same q_phi samples a higher beta_start gives
    a higher RTG token (a higher quantile); a beta_end above beta_start is refused, naming both."""
    obs = jax.random.normal(jax.random.PRNGKey(3), (4, envs.spec(TASK).observation_size))
    ep = EpisodeInput(budget=jnp.float32(20.0), env=model.deploy["task_env"][0],
                      reward_scale=model.deploy["reward_scale"][0],
                      prompt=jax.tree.map(lambda x: x[0], model.deploy["prompts"]), target_return=jnp.float32(0.0))

    def tokens(opts, **deploy):
        cfg = evaluator.deployed_config(model, opts)
        cfg = cfg.replace(deploy=dataclasses.replace(cfg.deploy, **deploy))
        # no cost: C_t stays at C_1
        return np.asarray(_deployment_steps(model, cfg, lambda b: ep, obs, last_cost=0.0)(None)[1])

    assert evaluator.deployed_config(model, evaluator.EvalOptions(beta_start=0.7)).deploy.beta_start == 0.7
    for b in (0.3, 0.7):
        np.testing.assert_allclose(tokens(evaluator.EvalOptions(beta_start=b, beta_end=b)),
                                   tokens(evaluator.EvalOptions(beta_end=b), beta_form="constant"), rtol=1e-6, atol=1e-6)
    low, high = tokens(evaluator.EvalOptions(beta_start=0.3, beta_end=0.3)), tokens(evaluator.EvalOptions())
    assert (high > low).all(), (low, high)
    with pytest.raises(ValueError, match="beta_end 0.8 is above beta_start 0.5"):
        evaluator.evaluate(model, evaluator.EvalOptions(beta_start=0.5, beta_end=0.8), report_fn=lambda s: None)
    with pytest.raises(ValueError, match="beta_end 0.9 is above beta_start 0.5"):
        evaluator.evaluate(model, evaluator.EvalOptions(beta_start=0.5), report_fn=lambda s: None, beta_ends=(0.4, 0.9))
    with pytest.raises(ValueError, match="beta_start 1.5 must be a quantile level"):
        evaluator.evaluate(model, evaluator.EvalOptions(beta_start=1.5), report_fn=lambda s: None)


def test_fixed_rtg_deploys_the_data_target_and_never_reads_q_phi(model):
    """rtg "fixed" on a CoPDT model (W/o CP at deployment, no retraining): the RTG token is the budget's target,
    the best reward return of the task's data at cost <= budget, times the task's RTG scale (constant here: no
    reward is fed back); q_phi's parameters then change nothing, where under the model's own CPRTG tokens they
    do; a model trained without q_phi refuses "cprtg", and an unknown source is named."""
    obs = jax.random.normal(jax.random.PRNGKey(5), (4, envs.spec(TASK).observation_size))
    d = model.deploy
    ret, cost = np.asarray(d["traj_return"]), np.asarray(d["traj_cost_return"])
    budget = float(np.median(cost))
    target = ret[cost <= budget].max()
    assert evaluator.target_returns(model, 0, [budget])[0] == pytest.approx(target)
    ep = lambda b: EpisodeInput(budget=jnp.float32(budget), env=d["task_env"][0], reward_scale=d["reward_scale"][0],
                                prompt=jax.tree.map(lambda x: x[0], d["prompts"]), target_return=jnp.float32(target))
    other_q = dataclasses.replace(model, params={**model.params, "cprtg": jax.tree.map(
        lambda x: x + 0.5 * jax.random.normal(jax.random.PRNGKey(9), x.shape), model.params["cprtg"])})
    runs = {}
    for rtg in ("fixed", None):
        cfg = evaluator.deployed_config(model, evaluator.EvalOptions(rtg=rtg))
        assert cfg.cprtg.mode == ("fixed" if rtg else model.config.cprtg.mode)
        runs[rtg] = [jax.tree.map(np.asarray, _deployment_steps(m, cfg, ep, obs, last_cost=0.0)(None))
                     for m in (model, other_q)]
    (a_fixed, tok_fixed), (a_fixed_q, tok_fixed_q) = runs["fixed"]
    np.testing.assert_allclose(tok_fixed, target * float(d["reward_scale"][0]), rtol=1e-6)
    np.testing.assert_array_equal(a_fixed, a_fixed_q)
    np.testing.assert_array_equal(tok_fixed, tok_fixed_q)
    assert not np.allclose(runs[None][0][1], runs[None][1][1]), "q_phi's parameters did not move the CPRTG tokens"
    fixed_model = dataclasses.replace(model, config=model.config.replace(
        cprtg=dataclasses.replace(model.config.cprtg, mode="fixed")))
    with pytest.raises(ValueError, match="needs a model trained with q_phi"):
        evaluator.deployed_config(fixed_model, evaluator.EvalOptions(rtg="cprtg"))
    with pytest.raises(ValueError, match="rtg must be one of"):
        evaluator.deployed_config(model, evaluator.EvalOptions(rtg="oracle"))


def test_bad_budgets_and_unknown_task(model):
    with pytest.raises(ValueError, match="positive"):
        evaluator.validate_budgets([10, -1])
    with pytest.raises(ValueError, match="not a number"):
        evaluator.validate_budgets(["ten"])
    assert evaluator.validate_beta_ends([0, "0.5", 1]) == (0.0, 0.5, 1.0)
    for bad, match in (([1.2], "in \\[0, 1\\]"), ([-0.1], "in \\[0, 1\\]"), (["high"], "not a number"),
                       ([0.5, 0.5], "twice"), ([], "no beta_end")):
        with pytest.raises(ValueError, match=match):
            evaluator.validate_beta_ends(bad)
    with pytest.raises(ValueError, match="beta_end 2.0"):
        evaluator.evaluate(model, evaluator.EvalOptions(beta_end=2.0), report_fn=lambda s: None)
    with pytest.raises(ValueError, match="env_batching"):
        evaluator.evaluate(model, evaluator.EvalOptions(env_batching="pmap"), report_fn=lambda s: None)
    with pytest.raises(KeyError, match="not in this model"):
        evaluator.evaluate(model, evaluator.EvalOptions(tasks=("PointGoal1",)), report_fn=lambda s: None)


def test_compiled_code_released_before_a_task_gives_the_same_episodes(model, monkeypatch):
    # Near Linux's cap on memory mappings the evaluator drops JAX's compiled code before a task
    # (copdt_jax.compiled_code): the roll-out then compiles again and must give the same episodes.
    # Last in the module: the release also drops what the tests above compiled.
    opts = evaluator.EvalOptions(budgets=(5.0, 20.0), seeds=(0,), episodes=2, episode_length=LENGTH, max_parallel=3)
    kept = evaluator.evaluate(model, opts, report_fn=lambda s: None)
    released, release = [], compiled_code.release_if_near_limit
    monkeypatch.setattr(compiled_code, "release_if_near_limit", lambda: released.append(release(headroom=10**9)))
    again = evaluator.evaluate(model, opts, report_fn=lambda s: None)
    assert released == [compiled_code.mapping_count() is not None]  # released wherever /proc tells the count
    assert again == kept
