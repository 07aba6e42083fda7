"""OSRL normalisation and the paper's aggregation against hand-computed values; report files."""

import json

import numpy as np
import pytest

from eval import report


def test_normalisation_matches_osrl_formula():
    np.testing.assert_allclose(report.normalized_reward([10.0, 30.0], rmin=10.0, rmax=50.0), [0.0, 0.5])
    # eps = 1 only when the budget is 0.
    np.testing.assert_allclose(report.normalized_cost([5.0, 0.0, 3.0], [10.0, 0.0, 0.0]), [0.5, 1.0, 4.0])


def _rows():
    rows = []
    # task A: budgets 10 and 20; costs 5/15 at b=10 (mean 1.0), 10/10 at b=20 (0.5) -> task cost 0.75 (safe)
    rows += report.episode_rows("A", [10, 10, 20, 20], [0, 1, 0, 1], [0, 0, 0, 0], [0, 10, 10, 10],
                                [5, 15, 10, 10], [100] * 4, rmin=0, rmax=10, action_mode="mean", beta_end=0.8)
    # task B: budget 10 only, cost 30 -> 3.0 (unsafe)
    rows += report.episode_rows("B", [10], [0], [0], [4], [30], [50], rmin=0, rmax=8, action_mode="mean", beta_end=0.8)
    return rows


def test_summary_averages_budgets_then_counts_safe_tasks():
    s = report.summarize(_rows())
    a, b = s["per_task"]
    assert a["task"] == "A" and a["normalized_cost"] == pytest.approx(0.75) and a["safe"]
    # reward: b=10 -> mean(0, 1) = 0.5, b=20 -> 1.0; task mean 0.75
    assert a["normalized_reward"] == pytest.approx(0.75)
    assert b["normalized_cost"] == pytest.approx(3.0) and not b["safe"]
    assert s["num_safe"] == 1 and s["num_tasks"] == 2
    assert s["mean_normalized_reward"] == pytest.approx((0.75 + 0.5) / 2)


def test_reports_written(tmp_path):
    rows = _rows()
    s = report.summarize(rows)
    paths = report.write_reports(str(tmp_path), rows, s, meta={"x": 1})
    assert json.loads(open(paths["json"]).read())["num_safe"] == 1
    table = open(paths["table"]).read()
    assert "**0.75**" in table
    # per budget: A at 10 costs (5 + 15) / 2 = 10 (within: 1.00, bold), reward (0 + 10) / 2 = 5 -> 0.50;
    # A at 20 costs 10 -> 0.50; B at 10 costs 30 -> 3.00 (over: not bold), reward 4 of 8 -> 0.50
    assert "| A | 10 | 10.0 | 5.0 | 0.50 | **1.00** |" in table
    assert "| A | 20 | 10.0 | 10.0 | 1.00 | **0.50** |" in table
    assert "| B | 10 | 30.0 | 4.0 | 0.50 | 3.00 |" in table
    assert open(paths["csv"]).read().count("\n") == len(rows) + 1
    assert open(paths["plot"], "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    report.plot_beta_sweep([dict(task="A", beta_end=b, normalized_reward=b, normalized_cost=b) for b in (0.5, 0.8)],
                           str(tmp_path / "beta.png"))
    assert (tmp_path / "beta.png").stat().st_size > 0


def test_atomic_writes_get_the_mode_of_a_plain_open(tmp_path):
    import os
    import stat

    mask = os.umask(0o027)
    try:
        plain = tmp_path / "plain.txt"
        plain.write_text("x")
        report.atomic_write(str(tmp_path / "a.json"), "{}")
        report.plot_budgets(report.summarize(_rows()), str(tmp_path / "b.png"))
    finally:
        os.umask(mask)
    want = stat.S_IMODE(plain.stat().st_mode)
    assert want == 0o640
    for name in ("a.json", "b.png"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == want, name
    assert not list(tmp_path.glob(".tmp-*"))
