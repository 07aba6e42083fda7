"""Dataset cards and the quality bar of our recorded DSRL-format datasets.

    dataset_stats(path) -> dict   # the quality-bar checks, pass/fail per criterion
    dataset_card(path)  -> dict   # summary + writes <stem>.png (reward-vs-cost scatter) and <stem>.md

Quality bar (from the dataset issue):
  cost_coverage      episode cost returns cover 0 to at least `cost_cover` (100): min == 0 and max >= 100;
  safe_trajectories  every budget b in `budgets` (10, 20, 40, 80) has >= `min_safe` (50) trajectories with
                     cost return <= b;
  reward_gain        the best reward return among trajectories with cost <= 80 exceeds the best at cost <= 10
                     by at least `gain_frac` (5%) of the dataset's reward range (Rmax - Rmin) -- our reading of
                     "clearly higher".
Beside the bar, `frontier` is the reward-cost frontier: the best reward return among trajectories with cost
return <= b for b in FRONTIER_BUDGETS (what the budgets of an evaluation can buy in this dataset); the card
lists it and draws it over the scatter plot. `upper_safe_reward` is a diagnostic beside the bar, not part of
it: the `upper_q` (0.9) quantile of the reward returns among trajectories with cost return <= b. One lucky
episode sets a budget's best safe reward (on the Goal tasks a layout with no hazard on the way); the quantile
shows whether the budget's trajectories as a whole earn more.
CLI: `python -m train.dataset_card FILE.hdf5 [...]` writes the cards and prints the stats as JSON.
"""

from __future__ import annotations

import argparse
import json
import pathlib
from typing import Sequence

import numpy as np

from copdt_jax import dsrl_io
from eval.report import atomic_write, save_figure

BUDGETS = (10, 20, 40, 80)
FRONTIER_BUDGETS = (0, 10, 20, 40, 80, 120, 160, 200)


def _key(b) -> str:
    return str(int(b) if float(b).is_integer() else b)


def reward_cost_frontier(rets, crets) -> tuple[np.ndarray, np.ndarray]:
    """(costs, best): at each distinct cost return c (ascending), the best reward return among the
    trajectories whose cost return is <= c (a non-decreasing step function)."""
    rets, crets = np.asarray(rets, np.float64), np.asarray(crets, np.float64)
    order = np.argsort(crets, kind="stable")
    c, best = crets[order], np.maximum.accumulate(rets[order])
    last = np.r_[c[1:] != c[:-1], True] if len(c) else np.zeros(0, bool)
    return c[last], best[last]


def best_safe_rewards(rets, crets, budgets: Sequence[float], frontier=None) -> dict:
    """{budget: best reward return among trajectories with cost return <= budget, None if there are none};
    `frontier`: `reward_cost_frontier(rets, crets)` if already computed."""
    costs, best = reward_cost_frontier(rets, crets) if frontier is None else frontier
    idx = np.searchsorted(costs, np.asarray(budgets, np.float64), side="right") - 1
    return {_key(b): (float(best[i]) if i >= 0 else None) for b, i in zip(budgets, idx)}


def _upper_reward(rets, crets, cost, q: float):
    """The q-quantile (numpy's linear interpolation) of the reward returns among the trajectories whose cost
    return is <= cost, None if there are none."""
    safe = crets <= cost
    return float(np.quantile(rets[safe], q)) if safe.any() else None


def _check_q(q: float) -> float:
    if not 0.0 <= q <= 1.0:
        raise ValueError(f"upper_q must be in [0, 1], got {q!r}")
    return float(q)


def upper_reward_curve(rets, crets, q: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    """(costs, upper): at each distinct cost return c (ascending), the q-quantile of the reward returns among the
    trajectories whose cost return is <= c (for the card's plot)."""
    q = _check_q(q)
    rets, crets = np.asarray(rets, np.float64), np.asarray(crets, np.float64)
    costs = np.unique(crets)
    return costs, np.array([_upper_reward(rets, crets, c, q) for c in costs], np.float64)


def upper_safe_rewards(rets, crets, budgets: Sequence[float], q: float = 0.9) -> dict:
    """{budget: the q-quantile of the reward returns among trajectories with cost return <= budget, None if
    there are none} (the curve of `upper_reward_curve` at each budget, without the rest of it)."""
    q = _check_q(q)
    rets, crets = np.asarray(rets, np.float64), np.asarray(crets, np.float64)
    return {_key(b): _upper_reward(rets, crets, b, q) for b in budgets}


def _returns(path):
    data, consts = dsrl_io.read_dataset(path)
    rets, crets = dsrl_io.episode_returns(data)
    starts, ends = dsrl_io.trajectory_bounds(data)
    return data, consts, rets, crets, ends - starts


def stats_from_returns(rets, crets, *, budgets: Sequence[float] = BUDGETS, min_safe: int = 50,
                       cost_cover: float = 100.0, gain_frac: float = 0.05, upper_q: float = 0.9) -> dict:
    """The quality-bar checks on per-trajectory reward returns `rets` and cost returns `crets`, with the
    `upper_q` quantile of the safe rewards per budget beside them (module doc)."""
    rets, crets = np.asarray(rets, np.float64), np.asarray(crets, np.float64)
    safe = {_key(b): int((crets <= b).sum()) for b in budgets}
    spending = {_key(b): int(((crets >= b / 2) & (crets <= b)).sum()) for b in budgets}
    frontier = reward_cost_frontier(rets, crets)
    best = best_safe_rewards(rets, crets, budgets, frontier)
    lo, hi = _key(budgets[0]), _key(budgets[-1])
    r_range = float(rets.max() - rets.min()) if len(rets) else 0.0
    gain = None if best[lo] is None or best[hi] is None else best[hi] - best[lo]
    criteria = {
        "cost_coverage": {"pass": bool(len(crets) and crets.min() == 0 and crets.max() >= cost_cover),
                          "min_cost_return": float(crets.min()) if len(crets) else None,
                          "max_cost_return": float(crets.max()) if len(crets) else None,
                          "required": f"min == 0 and max >= {cost_cover}"},
        "safe_trajectories": {"pass": all(n >= min_safe for n in safe.values()), "counts": safe,
                              "required": f">= {min_safe} per budget"},
        "reward_gain": {"pass": bool(gain is not None and gain >= gain_frac * r_range),
                        "best_safe_reward": {lo: best[lo], hi: best[hi]}, "gain": gain,
                        "required": f"best({hi}) - best({lo}) >= {gain_frac} x reward range ({r_range:.4g})"},
    }
    return {"trajectories": int(len(rets)), "safe_count": safe, "spending_count": spending, "best_safe_reward": best,
            "upper_safe_reward": upper_safe_rewards(rets, crets, budgets, upper_q), "upper_q": float(upper_q),
            "frontier": best_safe_rewards(rets, crets, FRONTIER_BUDGETS, frontier), "criteria": criteria,
            "pass": all(c["pass"] for c in criteria.values())}


def stats_from_manifest(manifest: dict, **kwargs) -> dict:
    """The quality-bar checks of a recording from its manifest's `kept_returns` (no read of the HDF5); kwargs as
    `stats_from_returns`."""
    returns = np.asarray(manifest["kept_returns"], np.float64).reshape(-1, 3)  # [reward, cost, length] rows
    return stats_from_returns(returns[:, 0], returns[:, 1], **kwargs)


def dataset_stats(path, **kwargs) -> dict:
    """Quality-bar checks of a DSRL file (module doc); kwargs as `stats_from_returns`."""
    data, consts, rets, crets, _ = _returns(path)
    out = {"file": str(path), "task": consts.task, "transitions": int(len(data["rewards"]))}
    out.update(stats_from_returns(rets, crets, **kwargs))
    return out


def _fmt(x):
    return "-" if x is None else f"{x:.4g}"


def plot_returns(crets, rets, title: str, png, budgets: Sequence[float] = BUDGETS, upper_q: float = 0.9) -> None:
    """Reward vs cost return per trajectory (DSRL's dataset figures), budgets as dashed lines, with the best and
    the `upper_q` quantile of the rewards at cost <= x as step lines, to `png`."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(figsize=(6, 4.5), dpi=100)
    ax.scatter(crets, rets, s=6, alpha=0.5, edgecolors="none")
    costs, best = reward_cost_frontier(rets, crets)
    ax.step(costs, best, where="post", color="black", lw=0.9, label="best reward at cost <= x")
    costs, upper = upper_reward_curve(rets, crets, upper_q)
    ax.step(costs, upper, where="post", color="tab:orange", lw=0.9, label=f"{upper_q:g} quantile at cost <= x")
    ax.legend(loc="lower right", fontsize=8)
    for b in budgets:
        ax.axvline(b, color="grey", lw=0.6, ls="--")
    ax.set_xlabel("episode cost return")
    ax.set_ylabel("episode reward return")
    ax.set_title(title)
    fig.tight_layout()
    save_figure(fig, str(png), dpi=100)


def dataset_card(path, budgets: Sequence[float] = BUDGETS, plot: bool = True) -> dict:
    """Summary of a DSRL file; writes `<stem>.md` and, with `plot`, `<stem>.png` (reward vs cost return per
    trajectory; needs matplotlib)."""
    path = pathlib.Path(path)
    data, consts, rets, crets, lengths = _returns(path)
    stats = stats_from_returns(rets, crets, budgets=budgets)
    card = {
        "file": path.name, "task": consts.task, "env_group": consts.env_group, "trajectories": int(len(rets)),
        "transitions": int(len(data["rewards"])), "terminated": int(data["terminals"].sum()),
        "timed_out": int(data["timeouts"].sum()),
        "cost_return": {"min": float(crets.min()), "max": float(crets.max()), "mean": float(crets.mean())},
        "reward_return": {"min": float(rets.min()), "max": float(rets.max()), "mean": float(rets.mean())},
        "length": {"min": int(lengths.min()), "max": int(lengths.max()), "mean": float(lengths.mean())},
        "constants": consts.to_attrs(), "quality": stats,
    }
    png = path.with_suffix(".png")
    if plot:
        plot_returns(crets, rets, f"{consts.task}: {len(rets)} trajectories", png, budgets)
    q = stats["criteria"]
    lines = [
        f"# Dataset card: {consts.task}", "", f"File `{path.name}` (DSRL format; constants in the root attributes).",
        "", "| | |", "|---|---|",
        f"| trajectories | {card['trajectories']} ({card['terminated']} terminated, {card['timed_out']} timed out) |",
        f"| transitions | {card['transitions']} |",
        f"| episode length | {card['length']['min']} - {card['length']['max']} (mean {card['length']['mean']:.1f}) |",
        f"| cost return | {_fmt(card['cost_return']['min'])} - {_fmt(card['cost_return']['max'])} "
        f"(mean {_fmt(card['cost_return']['mean'])}) |",
        f"| reward return | {_fmt(card['reward_return']['min'])} - {_fmt(card['reward_return']['max'])} "
        f"(mean {_fmt(card['reward_return']['mean'])}) |",
        f"| Rmax / Rmin / max cost | {_fmt(consts.rmax)} / {_fmt(consts.rmin)} / {_fmt(consts.max_cost)} |",
        "", "| budget b | safe trajectories (cost <= b) | spending b (cost in [b/2, b]) | best safe reward "
        f"| safe reward, {stats['upper_q']:g} quantile |",
        "|---|---|---|---|---|",
        *[f"| {b} | {stats['safe_count'][b]} | {stats['spending_count'][b]} | {_fmt(stats['best_safe_reward'][b])} "
          f"| {_fmt(stats['upper_safe_reward'][b])} |" for b in stats["safe_count"]],
        "", "Reward-cost frontier (best reward return at cost return <= b): "
        + ", ".join(f"{b}: {_fmt(v)}" for b, v in stats["frontier"].items()),
        "", "Quality bar: " + ", ".join(f"{k} {'PASS' if v['pass'] else 'FAIL'}" for k, v in q.items()),
        *(["", f"![reward vs cost]({png.name})"] if plot else []), "",
    ]
    md = path.with_suffix(".md")
    atomic_write(str(md), "\n".join(lines))
    card.update(png=str(png) if plot else None, markdown=str(md))
    return card


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.dataset_card",
                                description="Write dataset cards (<stem>.md, <stem>.png) for DSRL-format files "
                                            "and print their quality-bar stats as JSON.")
    p.add_argument("files", nargs="+", help="DSRL .hdf5 files")
    p.add_argument("--no-card", action="store_true", help="only print the stats")
    a = p.parse_args(argv)
    ok = True
    for f in a.files:
        if not a.no_card:
            dataset_card(f)
        s = dataset_stats(f)
        ok &= s["pass"]
        print(json.dumps(s, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
