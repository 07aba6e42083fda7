"""benchmarks/caution_bands.py: the per-caution, per-cost-band table against hand-computed values."""

import json

import pytest

from _scripts import load_benchmark

cb = load_benchmark("caution_bands")

# Eight episodes by hand: (reward, cost, u).
EPISODES = [(5.0, 0, 0.1), (7.0, 4, 0.2), (6.0, 30, 0.25),     # cautious: one paid cost and earned less
            (9.0, 0, 0.9), (8.0, 50, 0.95), (10.0, 120, 1.0),   # reckless, u = 1.0 in the closed last band
            (4.0, 10, 0.5), (3.0, 80, 0.5)]                     # cost exactly at lo and at hi


def _table(**kw):
    r, c, u = zip(*EPISODES)
    return cb.caution_bands(r, c, u, edges=(0.0, 0.3, 0.6, 1.0), **kw)


def test_bands_by_hand():
    t = _table()
    assert t["episodes"] == 8
    low, mid, reck = t["bands"]
    assert low["u"] == [0.0, 0.3]
    assert low["<=10"] == {"n": 2, "mean": 6.0, "max": 7.0}
    assert low["10-80"] == {"n": 1, "mean": 6.0, "max": 6.0}
    assert low[">80"] == {"n": 0, "mean": None, "max": None}
    assert low["within_level_gain"] == pytest.approx(-1.0)
    # cost 10 counts as <= lo, cost 80 as lo..hi (the bar's budgets are inclusive)
    assert mid["<=10"]["n"] == 1 and mid["10-80"] == {"n": 1, "mean": 3.0, "max": 3.0}
    assert mid["within_level_gain"] == pytest.approx(-1.0)
    assert reck["<=10"]["max"] == 9.0 and reck["10-80"]["max"] == 8.0 and reck[">80"]["n"] == 1
    assert t["best_safe"] == {"10": 9.0, "80": 9.0}
    assert t["top"]["<=10"][:2] == [[9.0, 0.0, 0.9], [7.0, 4.0, 0.2]]
    assert t["top"][">80"] == [[10.0, 120.0, 1.0]]
    assert sum(b[k]["n"] for b in t["bands"] for k in ("<=10", "10-80", ">80")) == 8


def test_top_and_bounds_follow_arguments():
    t = _table(lo=4, hi=50, top=1)
    assert t["best_safe"] == {"4": 9.0, "50": 9.0}
    assert t["top"]["4-50"] == [[8.0, 50.0, 0.95]]
    assert all(len(v) <= 1 for v in t["top"].values())


@pytest.mark.parametrize("kw, msg", [({"edges": (0.0,)}, "edges"), ({"edges": (0.0, 0.5, 0.5)}, "edges"),
                                     ({"lo": 80, "hi": 10}, "lo must be below hi")])
def test_bad_arguments(kw, msg):
    with pytest.raises(ValueError, match=msg):
        cb.caution_bands([1.0], [0.0], [0.5], **kw)


def test_cli_reads_rows(tmp_path, capsys):
    r, c, u = (list(x) for x in zip(*EPISODES))
    f = tmp_path / "rows.jsonl"
    f.write_text(json.dumps({"note": "no episodes"}) + "\n"
                 + json.dumps({"task": "T", "per_episode": {"reward": r, "cost": c, "u": u}}) + "\n")
    assert cb.main([str(f), "--edges", "0", "0.3", "0.6", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["task"] == "T" and out["bands"][0]["<=10"]["n"] == 2
    with pytest.raises(SystemExit, match="no row with per_episode for task 'U'"):
        cb.main([str(f), "--task", "U"])
    f.write_text(json.dumps({"task": "T", "per_episode": {"reward": r, "cost": c}}) + "\n")
    with pytest.raises(SystemExit, match=r"lacks \['u'\]"):
        cb.main([str(f)])
