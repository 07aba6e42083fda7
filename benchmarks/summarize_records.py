"""Summary table of recorded datasets from their manifests alone (no HDF5 needed), e.g. after a GPU recording.

    python benchmarks/summarize_records.py data/gpu --runs runs/behaviour [--plots]

For every recording manifest (`<stem>.json` written by `train.record.record`) under the given directories:
trajectories, cost-return range, safe trajectories per budget, best safe reward and its 0.9 quantile at the
lowest / highest budget and the quality bar (`train.dataset_card.stats_from_returns` on the manifest's
`kept_returns`), plus the training steps and seconds of every behaviour run the recording pooled (the
`metrics.jsonl` of each snapshot directory the manifest lists; `--runs ROOT` finds a directory recorded
elsewhere, e.g. on the GPU box, as `ROOT/<task>/<its last path component>`, and an older manifest's run as
`ROOT/<task>/seed<seed>`). `--plots` draws the reward-vs-cost scatter `<stem>.png` next to each manifest (a
card written with `--no-plot` links none). Prints a Markdown table, and the rows as JSON lines with `--json`.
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


def run_dirs(manifest: dict, runs_root: pathlib.Path | None) -> list[pathlib.Path | None]:
    """The behaviour-run directory of each snapshot directory the recording pooled, in the manifest's order.

    A directory is taken as recorded if it exists, else as `<runs_root>/<task>/<its last component>`; a
    manifest without a snapshot list gives `<runs_root>/<task>/seed<seed>`. None where no directory is found.
    """
    dirs = list(dict.fromkeys(s["dir"] for s in manifest.get("snapshots", [])))
    if not dirs:
        return [runs_root / manifest["task"] / f"seed{manifest['seed']}"] if runs_root is not None else []
    found = []
    for d in map(pathlib.Path, dirs):
        candidates = [d] + ([runs_root / manifest["task"] / d.name] if runs_root is not None else [])
        found.append(next((c for c in candidates if (c / "metrics.jsonl").exists()), None))
    return found


def _run_summary(run_dir: pathlib.Path | None) -> dict:
    t = training_summary(run_dir) if run_dir is not None else {}
    return dict(t, dir=str(run_dir)) if t else {}


def pooled_training(summaries: list[dict]) -> dict:
    """One run's summary as is; several runs' updates, env steps and seconds summed (over the runs found; the
    rate is the mean of theirs), each run's summary under 'runs' ({} for one not found)."""
    done = [t for t in summaries if t]
    if len(summaries) <= 1 or not done:
        return done[0] if done else {}
    total = {k: sum(t[k] for t in done) for k in ("updates", "planned_updates", "env_steps", "train_seconds")}
    rates = [t["steps_per_second_after_compile"] for t in done]
    total["steps_per_second_after_compile"] = (
        sum(rates) / len(rates) if rates and None not in rates else None)  # mean over the runs
    return {**total, "runs": summaries}


def summarize(manifest_path: pathlib.Path, runs_root: pathlib.Path | None, plots: bool) -> dict:
    m = json.loads(manifest_path.read_text())
    if "kept_returns" not in m:
        raise ValueError(f"{manifest_path}: no 'kept_returns' (a manifest from before they were recorded)")
    rets, crets, lengths = zip(*m["kept_returns"])
    s = stats_from_returns(rets, crets)
    row = {"task": m["task"], "file": m["file"], "episodes": m["episodes_rolled_out"],
           "trajectories": s["trajectories"], "transitions": m["transitions"], "cost_min": min(crets),
           "cost_max": max(crets), "safe": s["safe_count"], "spending": s["spending_count"],
           "best_safe_reward": s["best_safe_reward"], "upper_safe_reward": s["upper_safe_reward"],
           "frontier": s["frontier"],
           "bar": {k: v["pass"] for k, v in s["criteria"].items()}, "pass": s["pass"]}
    dirs = run_dirs(m, runs_root)
    if dirs:
        row["training"] = pooled_training([_run_summary(d) for d in dirs])
    if plots:
        plot_returns(crets, rets, f"{m['task']}: {len(rets)} trajectories", manifest_path.with_suffix(".png"))
    return row


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def markdown(rows) -> str:
    lo, hi = str(BUDGETS[0]), str(BUDGETS[-1])
    out = ["| task | trajectories (of episodes) | cost return | safe at " + " / ".join(map(str, BUDGETS))
           + f" | best safe reward {lo} -> {hi} | its 0.9 quantile {lo} -> {hi} | bar"
           " | PPO updates (env steps), seconds |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        b, u = r["best_safe_reward"], r["upper_safe_reward"]
        failed = [k for k, ok in r["bar"].items() if not ok]
        t = r.get("training") or {}
        train = (f"{t['updates']}/{t['planned_updates']} ({t['env_steps'] / 1e6:.1f}M), {t['train_seconds']:.0f}"
                 if t else "-")
        if "runs" in t:
            found = sum(bool(x) for x in t["runs"])
            train = f"{len(t['runs'])} runs pooled ({found} found): {train}"
        out.append(f"| {r['task']} | {r['trajectories']} ({r['episodes']}) | {r['cost_min']:.0f}-{r['cost_max']:.0f} | "
                   + " / ".join(str(r["safe"][str(k)]) for k in BUDGETS)
                   + f" | {_fmt(b[lo])} -> {_fmt(b[hi])} | {_fmt(u[lo])} -> {_fmt(u[hi])} "
                   f"| {'pass' if r['pass'] else 'fails ' + ', '.join(failed)} | {train} |")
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
