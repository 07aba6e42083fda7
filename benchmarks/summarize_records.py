"""Summary table of recorded datasets from their manifests alone (no HDF5 needed), e.g. after a GPU recording.

    python benchmarks/summarize_records.py data/gpu --runs runs/behaviour [--plots]

For every recording manifest (`<stem>.json` written by `train.record.record`) under the given directories:
trajectories, cost-return range, safe trajectories per budget, best safe reward at the lowest / highest
budget and the quality bar (`train.dataset_card.stats_from_returns` on the manifest's `kept_returns`), plus
the behaviour run's training steps and seconds (its `metrics.jsonl`). `--plots` draws the reward-vs-cost
scatter `<stem>.png` next to each manifest (a card written with `--no-plot` links none). Prints a Markdown
table, and the rows as JSON lines with `--json`.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from train.dataset_card import BUDGETS, plot_returns, stats_from_returns  # noqa: E402


def training_summary(run_dir: pathlib.Path) -> dict:
    """Updates, env steps and seconds of a behaviour run from its metrics.jsonl (empty dict if none)."""
    path = run_dir / "metrics.jsonl"
    if not path.exists():
        return {}
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    if not rows:
        return {}
    cfg = json.loads((run_dir / "config.json").read_text())["config"]
    steps = rows[-1]["update"] * cfg["num_envs"] * cfg["unroll_length"]
    later = rows[1:]  # every chunk runs the same number of updates; the first one includes the compilation
    return {"updates": rows[-1]["update"], "planned_updates": cfg["num_updates"], "env_steps": steps,
            "train_seconds": sum(r["seconds"] for r in rows), "first_chunk_seconds": rows[0]["seconds"],
            "steps_per_second_after_compile":
                steps * len(later) / len(rows) / sum(r["seconds"] for r in later) if later else None}


def summarize(manifest_path: pathlib.Path, runs_root: pathlib.Path | None, plots: bool) -> dict:
    m = json.loads(manifest_path.read_text())
    if "kept_returns" not in m:
        raise ValueError(f"{manifest_path}: no 'kept_returns' (a manifest from before they were recorded)")
    rets, crets, lengths = zip(*m["kept_returns"])
    s = stats_from_returns(rets, crets)
    row = {"task": m["task"], "file": m["file"], "episodes": m["episodes_rolled_out"],
           "trajectories": s["trajectories"], "transitions": m["transitions"], "cost_min": min(crets),
           "cost_max": max(crets), "safe": s["safe_count"], "best_safe_reward": s["best_safe_reward"],
           "bar": {k: v["pass"] for k, v in s["criteria"].items()}, "pass": s["pass"]}
    if runs_root is not None:
        row["training"] = training_summary(runs_root / m["task"] / f"seed{m['seed']}")
    if plots:
        plot_returns(crets, rets, f"{m['task']}: {len(rets)} trajectories", manifest_path.with_suffix(".png"))
    return row


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def markdown(rows) -> str:
    lo, hi = str(BUDGETS[0]), str(BUDGETS[-1])
    out = ["| task | trajectories (of episodes) | cost return | safe at " + " / ".join(map(str, BUDGETS))
           + f" | best safe reward {lo} -> {hi} | bar | PPO updates (env steps), seconds |",
           "|---|---|---|---|---|---|---|"]
    for r in rows:
        b = r["best_safe_reward"]
        failed = [k for k, ok in r["bar"].items() if not ok]
        t = r.get("training") or {}
        train = (f"{t['updates']}/{t['planned_updates']} ({t['env_steps'] / 1e6:.1f}M), {t['train_seconds']:.0f}"
                 if t else "-")
        out.append(f"| {r['task']} | {r['trajectories']} ({r['episodes']}) | {r['cost_min']:.0f}-{r['cost_max']:.0f} | "
                   + " / ".join(str(r["safe"][str(k)]) for k in BUDGETS)
                   + f" | {_fmt(b[lo])} -> {_fmt(b[hi])} | {'pass' if r['pass'] else 'fails ' + ', '.join(failed)} "
                   f"| {train} |")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("dirs", nargs="+", help="directories searched (recursively) for recording manifests")
    p.add_argument("--runs", default=None, help="behaviour-run root (<runs>/<task>/seed<seed>/metrics.jsonl)")
    p.add_argument("--plots", action="store_true", help="draw <stem>.png next to each manifest")
    p.add_argument("--json", action="store_true", help="also print one JSON line per dataset")
    a = p.parse_args(argv)
    manifests = sorted(m for d in a.dirs for m in pathlib.Path(d).rglob("*.json")
                       if m.name.startswith("Offline"))
    if not manifests:
        p.error(f"no recording manifests (Offline*.json) under {', '.join(a.dirs)}")
    rows = [summarize(m, pathlib.Path(a.runs) if a.runs else None, a.plots) for m in manifests]
    print(markdown(rows), end="")
    if a.json:
        for r in rows:
            print(json.dumps(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
