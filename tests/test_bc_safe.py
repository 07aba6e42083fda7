"""BC-Safe (copdt_jax.bc_safe, train.bc_safe, eval.evaluator.evaluate_bc_safe): the safe-data filter and
sampler against hand counts, the loss against a hand value, and end to end on the toy budget data, where a
policy cloned from the trajectories within budget b costs about what they cost on average (and not more
than b); save -> load gives the same episodes; `copdt eval` takes the model and refuses CoPDT-only options."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from copdt_jax import bc_safe, dsrl_io
from copdt_jax.dataset import build_bank
from test_budget_following import T, spend_then_stop_data
from _toy_env import toy_spec

TASK, BUDGETS = "ToyBCSafe", (1.0, 3.0, 6.0)


def _dataset(lengths, costs_per_traj, task):
    """Trajectories of the given lengths; trajectory i's obs[0] = i and its cost return costs_per_traj[i]."""
    keys = {k: [] for k in dsrl_io.KEYS}
    for i, (n, c) in enumerate(zip(lengths, costs_per_traj)):
        costs = np.zeros(n)
        costs[:c] = 1.0
        obs = np.stack([np.full(n + 1, float(i)), np.arange(n + 1) / 10.0], 1)
        keys["observations"].append(obs[:-1])
        keys["next_observations"].append(obs[1:])
        keys["actions"].append(np.full((n, 2), 0.1 * i))
        keys["rewards"].append(np.ones(n))
        keys["costs"].append(costs)
        keys["terminals"].append(np.zeros(n, bool))
        keys["timeouts"].append(np.eye(1, n, n - 1, dtype=bool)[0])
    data = {k: np.concatenate(v).astype(bool if k in ("terminals", "timeouts") else np.float32) for k, v in keys.items()}
    return dsrl_io.compute_constants(data, task, "ToyCost", max(lengths)), data


LENGTHS, COSTS = (3, 5, 6, 4), (0, 2, 5, 1)


def test_safe_step_weights_are_the_lengths_of_the_trajectories_within_the_budget():
    bank, info = build_bank([_dataset(LENGTHS, COSTS, "A")])
    w = bc_safe.safe_step_weights(bank, info, (1.0, 2.0, 5.0))
    np.testing.assert_array_equal(w, [[3, 0, 0, 4], [3, 5, 0, 4], [3, 5, 6, 4]])
    two, info2 = build_bank([_dataset(LENGTHS, COSTS, "A"), _dataset((4, 4), (2, 3), "B")])
    assert bc_safe.safe_step_weights(two, info2, (3.0,)).shape == (2, 6)  # 4 + 2 trajectories
    with pytest.raises(ValueError, match="task B has no trajectory with cost return <= budget 1 .*lowest is 2"):
        bc_safe.safe_step_weights(two, info2, (1.0, 3.0))


def test_sampled_steps_are_uniform_over_the_safe_steps_of_their_policy():
    bank, info = build_bank([_dataset(LENGTHS, COSTS, "A")])
    w = bc_safe.safe_step_weights(bank, info, (1.0, 5.0))
    obs, actions = bc_safe.sample_safe_steps(bank, jnp.asarray(w), jax.random.PRNGKey(0), 20_000)
    assert obs.shape == (2, 20_000, 2) and actions.shape == (2, 20_000, 2)
    traj = np.asarray(obs[..., 0]).astype(int)
    np.testing.assert_allclose(np.asarray(actions[..., 0]), 0.1 * traj, atol=1e-6)  # rows of the same step
    frac = [np.bincount(traj[p], minlength=4) / 20_000 for p in range(2)]
    np.testing.assert_allclose(frac[0], [3 / 7, 0, 0, 4 / 7], atol=0.015)  # budget 1: trajectories 0 and 3
    np.testing.assert_allclose(frac[1], np.array(LENGTHS) / 18, atol=0.015)
    steps = np.round(np.asarray(obs[1, :, 1]) * 10).astype(int)
    assert (steps < np.array(LENGTHS)[traj[1]]).all()  # never the extra final-observation row


def test_bc_loss_hand_value_ignores_padded_action_dimensions():
    pred = jnp.array([[0.5, 0.0, 9.0], [-0.5, 1.0, -9.0]])
    act = jnp.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]])
    # valid entries (first two columns): 0.25, 0, 1, 1 -> sum 2.25 over 2 x 2
    assert float(bc_safe.bc_loss(pred, act, jnp.array([1.0, 1.0, 0.0]))) == pytest.approx(2.25 / 4)


def test_config_refuses_bad_budgets_and_sizes():
    with pytest.raises(ValueError, match="budgets must be positive"):
        bc_safe.BCSafeConfig(budgets=(10.0, -1.0))
    with pytest.raises(ValueError, match="budgets must differ"):
        bc_safe.BCSafeConfig(budgets=(10.0, 10.0))
    with pytest.raises(ValueError, match="hidden layer sizes must be positive"):
        bc_safe.BCSafeConfig(hidden=(256, 0))
    with pytest.raises(ValueError, match="batch_size must be positive"):
        bc_safe.BCSafeConfig(batch_size=0)


@pytest.fixture(scope="module")
def toy_model(tmp_path_factory):
    import envs
    from train.bc_safe import train_bc_safe

    d = tmp_path_factory.mktemp("bc_safe")
    data = spend_then_stop_data()
    path = dsrl_io.write_dataset(d / f"{TASK}.hdf5", data, dsrl_io.compute_constants(data, TASK, "ToyCost", T))
    cfg = bc_safe.BCSafeConfig(budgets=BUDGETS, hidden=(64, 64), steps=1000, batch_size=128, updates_per_call=500)
    envs.register(toy_spec(episode_length=T, name=TASK))
    return train_bc_safe(cfg, [str(path)], d / "run", report=lambda s: None), data


def _costs(rows):
    from eval import report
    return {e["budget"]: e["cost_return"] for e in report.summarize(rows)["per_budget"]}


def test_bc_safe_costs_what_its_safe_data_cost(toy_model):
    """At budget b the clone of the trajectories within b spends about their mean cost (measured when written:
    0.50 / 2.06 / 3.81 against the data's 0.49 / 1.70 / 3.09), so it rises with b and stays within it."""
    from eval import evaluator
    from train.bc_safe import load_bc_safe_model

    model_dir, data = toy_model
    _, crets = dsrl_io.episode_returns(data)
    rows = evaluator.evaluate_bc_safe(load_bc_safe_model(model_dir),
                                      evaluator.EvalOptions(budgets=BUDGETS, episodes=16, seeds=(0,)),
                                      report_fn=lambda s: None)
    c = _costs(rows)
    assert c[1.0] < c[3.0] < c[6.0], c
    for b in BUDGETS:
        assert c[b] <= b and abs(c[b] - crets[crets <= b].mean()) <= 1.0, (b, c)
    assert all(r["beta_end"] is None and r["action_mode"] == "mean" for r in rows)


def test_saved_model_restores_the_trained_parameters_and_refuses_other_budgets(toy_model):
    from eval import evaluator
    from train.bc_safe import is_bc_safe_model, load_bc_safe_model

    model_dir, _ = toy_model
    model = load_bc_safe_model(model_dir)
    assert is_bc_safe_model(model_dir) and not is_bc_safe_model(model_dir.parent / "logs")
    assert jax.tree.leaves(model.params)[0].shape[0] == len(BUDGETS)  # one task x three budgets
    assert model.policy_index(0, 6.0) == 2
    with pytest.raises(ValueError, match="budget 10: BC-Safe has one policy per trained budget"):
        evaluator.evaluate_bc_safe(model, evaluator.EvalOptions(budgets=(10.0,), episodes=1, seeds=(0,)))
    with pytest.raises(ValueError, match="option.s. beta_end, rtg do not apply"):
        evaluator.evaluate_bc_safe(model, evaluator.EvalOptions(beta_end=0.5, rtg="fixed"))


def test_copdt_eval_reports_a_bc_safe_model(toy_model, tmp_path, capsys):
    from train import cli

    model_dir, _ = toy_model
    out = tmp_path / "eval"
    assert cli.main(["--no-compile-cache", "eval", str(model_dir), "--budgets", "1", "6", "--episodes", "4",
                     "--seeds", "0", "--out", str(out)]) == 0
    assert "| task | BC-Safe reward | BC-Safe cost | safe |" in capsys.readouterr().out
    meta = json.loads((out / "summary.json").read_text())["meta"]
    assert meta["variant"] == "BC-Safe" and meta["options"]["budgets"] == [1.0, 6.0]
    assert cli.main(["--no-compile-cache", "eval", str(model_dir), "--budgets", "1", "--rtg", "fixed"]) == 2
    assert "do not apply" in capsys.readouterr().err


def test_copdt_bc_safe_trains_from_the_command_line_and_never_overwrites_a_run(toy_model, tmp_path, capsys):
    from train import cli

    path = next(toy_model[0].parent.parent.glob("*.hdf5"))
    assert cli.main(["bc-safe", "--data", str(path), "--out", str(tmp_path / "r"), "--budgets", "0.5",
                     "--steps", "10"]) == 0  # cost 0 trajectories exist: budget 0.5 is served
    assert cli.main(["bc-safe", "--data", str(path), "--out", str(tmp_path / "r"), "--steps", "10"]) == 2
    assert "already holds a run" in capsys.readouterr().err  # nothing overwritten


def test_save_then_load_gives_the_same_parameters_and_configuration(tmp_path):
    from train.bc_safe import load_bc_safe_model, save_bc_safe_model

    bank, info = build_bank([_dataset(LENGTHS, COSTS, "A")])
    cfg = bc_safe.BCSafeConfig(budgets=(1.0, 5.0), hidden=(8,), steps=4, updates_per_call=2)
    init, run = bc_safe.make_bc_safe_train(cfg, bank, bc_safe.safe_step_weights(bank, info, cfg.budgets), info.act_dim)
    state, _ = run(init(jax.random.PRNGKey(1)), jax.random.PRNGKey(2))
    model = load_bc_safe_model(save_bc_safe_model(tmp_path / "m", cfg, state.params, info))
    assert model.config == cfg and model.config.optim.grad_clip == float("inf")
    assert (model.obs_dim, model.act_dim, model.tasks) == (info.obs_dim, info.act_dim, info.constants)
    jax.tree.map(np.testing.assert_array_equal, model.params, jax.device_get(state.params))
