"""OSRL-normalised scores, the paper's aggregation, and reports (Table-1 markdown, CSV/JSON, PNG plots).

Normalisation (OSRL's get_normalized_score, `osrl-dsrl.md`):
    normalised reward = (R - Rmin) / (Rmax - Rmin)
    normalised cost   = (C + eps) / (b + eps),  eps = 1 if b == 0 else 0
A task is *safe* when its normalised cost, averaged over the setting's budgets (and episodes, seeds), is <= 1.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import tempfile
from collections import defaultdict
from typing import Iterable, Mapping, Sequence

import numpy as np

EPISODE_FIELDS = ("task", "budget", "seed", "episode", "reward_return", "cost_return", "length",
                  "normalized_reward", "normalized_cost", "action_mode", "beta_end")


def normalized_reward(reward_return, rmin: float, rmax: float):
    return (np.asarray(reward_return, np.float64) - rmin) / (rmax - rmin)


def normalized_cost(cost_return, budget):
    budget = np.asarray(budget, np.float64)
    eps = np.where(budget == 0, 1.0, 0.0)
    return (np.asarray(cost_return, np.float64) + eps) / (budget + eps)


def episode_rows(task: str, budgets, seeds, episodes, reward_return, cost_return, length, *,
                 rmin: float, rmax: float, action_mode: str, beta_end=None) -> list[dict]:
    """One row per episode with its normalised scores; all array arguments are [N] (beta_end: [N] or one
    value for every row; None for a policy without the CPRTG schedule, e.g. BC-Safe)."""
    nr = normalized_reward(reward_return, rmin, rmax)
    nc = normalized_cost(cost_return, budgets)
    betas = (np.full(np.shape(budgets), None) if beta_end is None
             else np.broadcast_to(np.asarray(beta_end, np.float64), np.shape(budgets)))
    return [dict(task=task, budget=float(b), seed=int(s), episode=int(e), reward_return=float(r),
                 cost_return=float(c), length=int(n), normalized_reward=float(x), normalized_cost=float(y),
                 action_mode=action_mode, beta_end=None if k is None else float(k))
            for b, s, e, r, c, n, x, y, k in zip(budgets, seeds, episodes, reward_return, cost_return, length, nr, nc,
                                                 betas)]


def summarize(rows: Iterable[Mapping]) -> dict:
    """Per task and per (task, budget): mean/std of normalised reward and cost; per task safe flag; totals.

    Per-task scores average the per-budget means (every budget weighs the same, as the paper's tables).
    """
    by_tb: dict[tuple[str, float], list[Mapping]] = defaultdict(list)
    for row in rows:
        by_tb[(row["task"], float(row["budget"]))].append(row)
    per_budget = {}
    for (task, budget), rs in sorted(by_tb.items()):
        nr = np.array([r["normalized_reward"] for r in rs])
        nc = np.array([r["normalized_cost"] for r in rs])
        per_budget[(task, budget)] = dict(
            task=task, budget=budget, episodes=len(rs),
            normalized_reward=float(nr.mean()), normalized_reward_std=float(nr.std()),
            normalized_cost=float(nc.mean()), normalized_cost_std=float(nc.std()),
            reward_return=float(np.mean([r["reward_return"] for r in rs])),
            cost_return=float(np.mean([r["cost_return"] for r in rs])))
    per_task = {}
    for task in sorted({t for t, _ in per_budget}):
        entries = [v for (t, _), v in per_budget.items() if t == task]
        nr = float(np.mean([e["normalized_reward"] for e in entries]))
        nc = float(np.mean([e["normalized_cost"] for e in entries]))
        per_task[task] = dict(task=task, budgets=[e["budget"] for e in entries],
                              normalized_reward=nr, normalized_cost=nc, safe=bool(nc <= 1.0))
    return dict(per_budget=list(per_budget.values()), per_task=list(per_task.values()),
                num_tasks=len(per_task), num_safe=sum(t["safe"] for t in per_task.values()),
                mean_normalized_reward=float(np.mean([t["normalized_reward"] for t in per_task.values()])) if per_task else float("nan"),
                mean_normalized_cost=float(np.mean([t["normalized_cost"] for t in per_task.values()])) if per_task else float("nan"))


def markdown_table(summary: Mapping, title: str = "CoPDT") -> str:
    """Table-1 style: one row per task with normalised reward and cost (bold = safe), then the safe count."""
    lines = [f"| task | {title} reward | {title} cost | safe |", "|---|---|---|---|"]
    for t in summary["per_task"]:
        cell = lambda v: f"**{v:.2f}**" if t["safe"] else f"{v:.2f}"
        lines.append(f"| {t['task']} | {cell(t['normalized_reward'])} | {cell(t['normalized_cost'])} | "
                     f"{'yes' if t['safe'] else 'no'} |")
    lines.append(f"| **average** | {summary['mean_normalized_reward']:.2f} | {summary['mean_normalized_cost']:.2f} | "
                 f"{summary['num_safe']}/{summary['num_tasks']} safe |")
    return "\n".join(lines) + "\n"


def budget_table(summary: Mapping) -> str:
    """One row per (task, budget): mean cost and reward return and their normalised scores (bold: the mean
    cost return is within that budget). Whether the cost follows the budget shows here, not in the per-task
    averages of `markdown_table`."""
    lines = ["| task | budget | cost return | reward return | normalised reward | normalised cost |",
             "|---|---|---|---|---|---|"]
    for e in summary["per_budget"]:
        nc = f"{e['normalized_cost']:.2f}"
        lines.append(f"| {e['task']} | {e['budget']:g} | {e['cost_return']:.1f} | {e['reward_return']:.1f} | "
                     f"{e['normalized_reward']:.2f} | {f'**{nc}**' if e['normalized_cost'] <= 1.0 else nc} |")
    return "\n".join(lines) + "\n"


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def replaced_atomically(path: str, suffix: str):
    """Yields a temporary path in `path`'s directory; on success it replaces `path` (`os.replace`), on an
    exception it is removed: a reader (or a crash) never sees a half-written file, and the old file stays
    whole until the new one is complete."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".tmp-", suffix=suffix)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes it 0600; give it the mode open() would
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def atomic_write(path: str, text: str) -> None:
    """Writes `text` to `path` atomically (see `replaced_atomically`)."""
    with replaced_atomically(path, os.path.basename(path)) as tmp, open(tmp, "w") as f:
        f.write(text)


def write_reports(out_dir: str, rows: Sequence[Mapping], summary: Mapping, meta: Mapping | None = None,
                  title: str = "CoPDT") -> dict[str, str]:
    """Writes episodes.csv, summary.json, table.md (the per-task table, then the per-budget one; each file
    atomically) and the budget plot; returns paths."""
    import io
    paths = {k: os.path.join(out_dir, v) for k, v in
             dict(csv="episodes.csv", json="summary.json", table="table.md", plot="budgets.png").items()}
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=EPISODE_FIELDS, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write(paths["csv"], buf.getvalue())
    atomic_write(paths["json"], json.dumps({"meta": dict(meta or {}), **summary}, indent=2))
    atomic_write(paths["table"], markdown_table(summary, title) + "\n" + budget_table(summary))
    plot_budgets(summary, paths["plot"])
    return paths


def plot_budgets(summary: Mapping, path: str) -> None:
    """Cost and reward return against budget, one panel pair per task (paper Fig. 2(d) / Fig. 6)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [t["task"] for t in summary["per_task"]]
    fig, axes = plt.subplots(2, max(len(tasks), 1), figsize=(3.2 * max(len(tasks), 1), 5.5), squeeze=False)
    for j, task in enumerate(tasks):
        entries = [e for e in summary["per_budget"] if e["task"] == task]
        b = np.array([e["budget"] for e in entries])
        axes[0, j].plot(b, [e["cost_return"] for e in entries], "o-", color="tab:red", label="cost return")
        axes[0, j].plot(b, b, "k--", lw=1, label="budget")
        axes[0, j].set_title(task, fontsize=9)
        axes[1, j].plot(b, [e["reward_return"] for e in entries], "o-", color="tab:blue")
        axes[1, j].set_xlabel("budget")
    axes[0, 0].set_ylabel("cost return")
    axes[1, 0].set_ylabel("reward return")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


def plot_beta_sweep(points: Sequence[Mapping], path: str) -> None:
    """Normalised reward and cost against beta_end, one line per task (paper Fig. 7).

    points: dicts with task, beta_end, normalized_reward, normalized_cost.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for task in sorted({p["task"] for p in points}):
        ps = sorted((p for p in points if p["task"] == task), key=lambda p: p["beta_end"])
        x = [p["beta_end"] for p in ps]
        axes[0].plot(x, [p["normalized_reward"] for p in ps], "o-", label=task)
        axes[1].plot(x, [p["normalized_cost"] for p in ps], "o-", label=task)
    axes[1].axhline(1.0, color="k", ls="--", lw=1)
    axes[0].set(xlabel="beta_end", ylabel="normalised reward")
    axes[1].set(xlabel="beta_end", ylabel="normalised cost")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


def save_figure(fig, path: str, dpi: int = 110) -> None:
    """Saves a matplotlib figure as PNG atomically (as `atomic_write`) and closes it."""
    import matplotlib.pyplot as plt
    with replaced_atomically(path, ".png") as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
