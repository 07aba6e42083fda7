"""End to end: CoPDT trained on data that cover the budgets keeps to the budget it is deployed with.

The task is tests/_toy_env.py's ToyCost (each step a fresh target x ~ U(-1, 1) is observed; reward
1 - (a0 - x)^2, cost 1 when a0 > 0.5), registered under its own name. The behaviour data are known by
construction: each trajectory has an allowance A in {0, ..., 8} and tracks the target (a0 = x, which costs on
the steps where x > 0.5, a quarter of them) until it has spent A, then keeps a0 <= 0.4 (no cost, a little
less reward). So a budget b in [0, 8] is served by the data's own behaviour, spend b then stop, and a policy
that has learnt the CTG conditioning (Eq. 11 with the CPRTG tokens of Eq. 10, Algorithm 2) spends about b:
costs rise with the budget and stay near it. (Measured when written: cost return 1.25 / 3.19 / 5.38 at
budgets 1 / 3 / 6, about 35 s on 2 CPU cores.)
"""

import numpy as np
import pytest

from copdt_jax import config as C
from copdt_jax import dsrl_io

from _toy_env import toy_spec

TASK, T, N_TRAJ = "ToyBudget", 24, 240
BUDGETS = (1.0, 3.0, 6.0)


def spend_then_stop_data(seed: int = 0) -> dict:
    """N_TRAJ DSRL trajectories of T steps of the ToyCost dynamics under the spend-A-then-stop behaviour."""
    rng = np.random.default_rng(seed)
    keys = {k: [] for k in dsrl_io.KEYS}
    for _ in range(N_TRAJ):
        allowance, spent = int(rng.integers(0, 9)), 0.0
        xs = rng.uniform(-1.0, 1.0, T + 1)
        acts, rews, costs = [], [], []
        for x in xs[:T]:
            a0 = float(np.clip((x if spent < allowance else min(x, 0.4)) + 0.02 * rng.normal(), -1.0, 1.0))
            c = float(a0 > 0.5)
            spent += c
            acts.append([a0, 0.0])
            rews.append(1.0 - (a0 - x) ** 2)
            costs.append(c)
        t = np.arange(T + 1) / 10.0
        keys["observations"].append(np.stack([xs[:T], t[:T]], 1))
        keys["next_observations"].append(np.stack([xs[1:], t[1:]], 1))
        keys["actions"].append(np.array(acts))
        keys["rewards"].append(np.array(rews))
        keys["costs"].append(np.array(costs))
        keys["terminals"].append(np.zeros(T, bool))
        keys["timeouts"].append(np.eye(1, T, T - 1, dtype=bool)[0])
    return {k: np.concatenate(v).astype(bool if k in ("terminals", "timeouts") else np.float32)
            for k, v in keys.items()}


def small_cfg() -> C.CoPDTConfig:
    opt = C.OptimConfig(learning_rate=1e-3, warmup_steps=50)
    return C.CoPDTConfig(
        codec=C.CodecConfig(state_dim=4, action_dim=2, hidden=(32,), steps=200, batch_size=64, optim=opt),
        prompt=C.PromptConfig(z_dim=4, encoder_hidden=(32,), decoder_hidden=(32,), prompt_len=T,
                              prompts_per_task=2, steps=200, batch_size=32, optim=opt),
        cprtg=C.CPRTGConfig(state_head_dim=8, state_head_hidden=(16,), hidden=(64, 32)),
        dt=C.DTConfig(embed_dim=32, num_layers=1, num_heads=2, context_len=4, state_head_dim=8,
                      state_head_hidden=(16,), action_head_dim=4, action_head_hidden=(16,), action_out_hidden=(16,),
                      max_timestep=T + 4, steps=1500, batch_size=64, dropout=0.0, cost_scale=0.1,
                      traj_sampling="uniform", optim=opt),
        deploy=C.DeployConfig(num_rtg_samples=64), updates_per_call=100)


def test_the_data_cover_the_budgets():
    data = spend_then_stop_data()
    _, crets = dsrl_io.episode_returns(data)
    assert len(crets) == N_TRAJ and crets.min() == 0 and crets.max() >= 8
    for b in BUDGETS:  # some trajectories spend each budget exactly
        assert (crets == b).sum() >= 10, (b, np.bincount(crets.astype(int)))


@pytest.fixture(scope="module")
def costs_per_budget(tmp_path_factory):
    import envs
    from eval import evaluator, report
    from train import pipeline

    d = tmp_path_factory.mktemp("budget")
    data = spend_then_stop_data()
    path = dsrl_io.write_dataset(d / f"{TASK}.hdf5", data, dsrl_io.compute_constants(data, TASK, "ToyCost", T))
    model = pipeline.load_model(pipeline.train_copdt(small_cfg(), [str(path)], d / "run", progress=False,
                                                     report=lambda s: None))
    envs.register(toy_spec(episode_length=T, name=TASK))
    rows = evaluator.evaluate(model, evaluator.EvalOptions(budgets=BUDGETS, episodes=16, seeds=(0,)),
                              report_fn=lambda s: None)
    return {e["budget"]: e["cost_return"] for e in report.summarize(rows)["per_budget"]}


def test_cost_rises_with_the_budget_and_stays_near_it(costs_per_budget):
    c = costs_per_budget
    assert c[1.0] + 1.0 < c[3.0] and c[3.0] + 1.0 < c[6.0], c
    for b in BUDGETS:
        assert abs(c[b] - b) <= 1.0, c
