"""The `copdt` command line end to end on a bundled dataset, at smoke scale: train -> eval -> sweep, the files
each writes, and one-line errors (exit status 2) that leave what was written untouched."""

import csv
import dataclasses
import json
import pathlib

import pytest

from eval import evaluator
from train import cli

DATA = next((pathlib.Path(__file__).resolve().parents[1] / "data" / "bundled").glob("OfflineSwimmerVelocityGymnasium-v1-*.hdf5"))
# 4 episodes a chunk: the sweep's 8 (two beta_ends) then run in the shapes of the eval's 4, and its roll-out
# comes from the compilation cache instead of compiling again.
EVAL = ["--episodes", "2", "--seeds", "0", "--episode-length", "12", "--max-parallel", "4"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "run"
    assert cli.main(["train", "--data", str(DATA), "--out", str(out), "--steps-scale", "0.002", "--no-progress"]) == 0
    return out


def test_train_eval_and_sweep_write_their_reports(run, capsys, monkeypatch):
    model = run / "model"
    assert (model).is_dir() and (run / "logs").is_dir()
    assert cli.main(["eval", str(model), "--budgets", "10", "30", *EVAL]) == 0
    out = capsys.readouterr().out
    assert "SwimmerVelocityV1" in out and "reports:" in out
    with open(run / "eval" / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * 1 * 2  # budgets x seeds x episodes
    assert sorted({float(r["budget"]) for r in rows}) == [10.0, 30.0]
    assert all(int(r["length"]) == 12 for r in rows)  # Swimmer never terminates: the cap ends every episode
    summary = json.loads((run / "eval" / "summary.json").read_text())
    assert summary["num_tasks"] == 1 and summary["meta"]["options"]["budgets"] == [10.0, 30.0]
    assert (run / "eval" / "budgets.png").stat().st_size > 1000
    assert summary["meta"]["variant"] == "CoPDT" and summary["meta"]["options"]["rtg"] is None

    # --rtg fixed: the same model with CDT's hand-set targets, reported as the W/o CP ablation. The fixed-target
    # roll-out is its own compilation (about 30 s of Swimmer here) and tests/test_evaluator.py runs it; this
    # test checks the command's plumbing, so the spy hands the evaluator the options it was given (their
    # deployed config must be the fixed-target one), then rolls out with the eval's compiled CPRTG graph.
    deployed, real_evaluate = [], evaluator.evaluate

    def spy(model_, opts, **kw):
        deployed.append(evaluator.deployed_config(model_, opts).cprtg.mode)
        return real_evaluate(model_, dataclasses.replace(opts, rtg=None), **kw)

    monkeypatch.setattr(evaluator, "evaluate", spy)
    assert cli.main(["eval", str(model), "--rtg", "fixed", "--budgets", "10", "30", *EVAL,
                     "--out", str(run / "eval_fixed")]) == 0
    monkeypatch.setattr(evaluator, "evaluate", real_evaluate)
    assert deployed == ["fixed"]
    assert "W/o CP" in capsys.readouterr().out
    fixed = json.loads((run / "eval_fixed" / "summary.json").read_text())
    assert fixed["meta"]["variant"] == "W/o CP" and fixed["meta"]["options"]["rtg"] == "fixed"

    assert cli.main(["sweep", str(model), "--beta-ends", "0.5", "0.9", "--budgets", "10", "30", *EVAL]) == 0
    points = json.loads((run / "eval" / "beta_sweep.json").read_text())
    assert sorted(p["beta_end"] for p in points) == [0.5, 0.9] and {p["task"] for p in points} == {"SwimmerVelocityV1"}
    assert (run / "eval" / "beta_sweep.png").is_file()


def test_bad_arguments_fail_with_one_line_and_touch_nothing(run, tmp_path, capsys):
    model = run / "model"
    before = {p: p.read_bytes() for p in sorted(model.rglob("*")) if p.is_file()}
    assert cli.main(["eval", str(model), "--tasks", "NoSuchTask", "--out", str(tmp_path / "e"), *EVAL]) == 2
    assert "NoSuchTask" in capsys.readouterr().err and not (tmp_path / "e").exists()
    with pytest.raises(SystemExit):  # argparse: a budget must be positive
        cli.main(["eval", str(model), "--budgets", "-5"])
    assert "positive" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a beta_end is a quantile level
        cli.main(["sweep", str(model), "--beta-ends", "0.5", "1.5"])
    assert "quantile level in [0, 1]" in capsys.readouterr().err
    assert cli.main(["train", "--data", str(tmp_path / "missing.hdf5"), "--out", str(tmp_path / "r")]) == 2
    assert "missing.hdf5" in capsys.readouterr().err
    assert cli.main(["train", "--data", str(DATA), "--out", str(run), "--steps-scale", "0.002", "--no-progress"]) == 2
    assert "resume" in capsys.readouterr().err
    assert before == {p: p.read_bytes() for p in sorted(model.rglob("*")) if p.is_file()}
