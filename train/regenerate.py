"""Regenerate a kept run's dataset from its recording recipe: `copdt regenerate data/behaviour/PointGoal2 --out D`.

We keep behaviour runs, not the datasets: a run directory (`data/behaviour/<task>/`) holds the snapshots and
`recording.json`, the recipe of the recording that passed the quality bar (a recording that pooled several runs
keeps one subdirectory per run beside its recipe, as `data/behaviour/PointPush1/` does). The recipe gives the settings of
`train.record.record` (seed, roll-outs a snapshot and noise level, noise levels, grid, cells, cost cap, task
options, budget-spending episodes), the run directories pooled, and what that recording wrote and where (file
name, quality bar, backend). `regenerate` records with those settings and compares: on the recipe's backend
the file name (hence the kept count and max cost) comes out the same; on another backend the roll-outs part
by float rounding, so the file can differ a little, and the report says so.

    copdt regenerate --all --out data/                      # every kept run with a recipe
    copdt regenerate data/behaviour/PointGoal2 --print-command   # the equivalent `copdt record` line
    copdt regenerate --all --list                           # what each recipe wrote: trajectories, safe counts
    copdt regenerate data/behaviour/PointGoal2 --recipe-from D/Offline...-935-320.json --recorded-on "H200, 2026-12-20"
                                                 # write the recipe of a recording (its manifest) of this run
    copdt regenerate data/behaviour/PointPush1 --recipe-from D/Offline...-869-853.json --recorded-on "H200, ..." \
        --pooled-runs h200-20261224 h200-20261224-cont     # ... of a recording that pooled two runs
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import shlex
import sys
from typing import Any

RECIPE_FILE = "recording.json"
SPENDER_DIR = "spender"  # a kept run's budget-spending spender snapshot (`train.record.SpendSwitch`) lives here
FORMAT = "copdt-recording-recipe/1"
KEPT_RUNS = pathlib.Path(__file__).resolve().parents[1] / "data" / "behaviour"


@dataclasses.dataclass(frozen=True)
class RecordingRecipe:
    """One recording of a kept run (`train.record.record`'s arguments, and what it wrote)."""
    task: str
    file: str                                    # the DSRL file name it wrote: env id, max cost, trajectories
    seed: int = 0
    episodes_per_snapshot: int = 10
    noise_levels: tuple[float, ...] = (0.0, 0.2)
    grid: tuple[int, int] = (60, 50)
    max_per_bin: int = 10
    cost_max: float | None = None
    env_options: dict = dataclasses.field(default_factory=dict)
    runs: tuple[str, ...] = (".",)               # run directories pooled, relative to the recipe's directory
    recorded_on: str = ""                        # backend / card and date, for the report
    bar: dict = dataclasses.field(default_factory=dict)   # the recorded file's `dataset_stats`: safe counts, pass
    software: dict = dataclasses.field(default_factory=dict)  # the recording manifest's package versions, backend
    # budget-spending episodes: {"spender": snapshot path relative to the recipe's directory, "episodes",
    # "allowance_max", "at"} (`train.record.SpendSwitch`), or None
    spend: dict | None = None

    def spend_switch(self, run_dir):
        """The recipe's `train.record.SpendSwitch` for the run directory `run_dir`, or None."""
        from train.record import SpendSwitch  # noqa: PLC0415

        if self.spend is None:
            return None
        return SpendSwitch(pathlib.Path(run_dir) / self.spend["spender"], int(self.spend["episodes"]),
                           float(self.spend["allowance_max"]), self.spend["at"])

    def record_kwargs(self, run_dir) -> dict:
        return dict(seed=self.seed, episodes_per_snapshot=self.episodes_per_snapshot,
                    noise_levels=self.noise_levels, grid=self.grid, max_per_bin=self.max_per_bin,
                    cost_max=self.cost_max, spend=self.spend_switch(run_dir))


_TYPES = {"task": str, "file": str, "seed": int, "episodes_per_snapshot": int, "noise_levels": list,
          "grid": list, "max_per_bin": int, "cost_max": (int, float, type(None)), "env_options": dict,
          "runs": list, "recorded_on": str, "bar": dict, "software": dict, "spend": (dict, type(None))}


def load_recipe(run_dir) -> RecordingRecipe:
    """The recipe in `run_dir/recording.json`; a missing file, another format, an unknown key or a value of
    the wrong type is a ValueError / FileNotFoundError naming the file and the key."""
    path = pathlib.Path(run_dir) / RECIPE_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no recording recipe (a kept run has {RECIPE_FILE} beside its snapshots)")
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not JSON ({e})") from None
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        got = raw.get("format") if isinstance(raw, dict) else type(raw).__name__
        raise ValueError(f"{path}: not a recording recipe (format {got!r}, want {FORMAT!r})")
    fields: dict[str, Any] = {k: v for k, v in raw.items() if k != "format"}
    for key, value in fields.items():
        if key not in _TYPES:
            raise ValueError(f"{path}: unknown key {key!r} (known: {', '.join(sorted(_TYPES))})")
        if isinstance(value, bool) or not isinstance(value, _TYPES[key]):
            raise ValueError(f"{path}: key {key!r} has {value!r}, want {_TYPES[key]}")
    for key in ("task", "file"):
        if key not in fields:
            raise ValueError(f"{path}: key {key!r} is missing")
    if "grid" in fields and (len(fields["grid"]) != 2 or not all(isinstance(g, int) for g in fields["grid"])):
        raise ValueError(f"{path}: key 'grid' has {fields['grid']!r}, want [cost bins, reward bins]")
    if "noise_levels" in fields and not all(isinstance(x, (int, float)) and not isinstance(x, bool) and x >= 0
                                            for x in fields["noise_levels"]):
        raise ValueError(f"{path}: key 'noise_levels' has {fields['noise_levels']!r}, want action-noise sigmas >= 0")
    if "runs" in fields and not (fields["runs"] and all(isinstance(r, str) for r in fields["runs"])):
        raise ValueError(f"{path}: key 'runs' has {fields['runs']!r}, want run directories relative to {path.parent}")
    spend = fields.get("spend")
    if spend is not None and not (set(spend) == {"spender", "episodes", "allowance_max", "at"}
                                  and isinstance(spend["spender"], str) and spend["at"] in ("start", "end")
                                  and isinstance(spend["episodes"], int) and spend["episodes"] >= 1
                                  and isinstance(spend["allowance_max"], (int, float)) and spend["allowance_max"] > 0):
        raise ValueError(f"{path}: key 'spend' has {spend!r}, want {{\"spender\": snapshot path relative to "
                         f"{path.parent}, \"episodes\": int >= 1, \"allowance_max\": number > 0, "
                         f"\"at\": \"start\" or \"end\"}}")
    from copdt_jax.dsrl_io import parse_dsrl_filename  # noqa: PLC0415

    if parse_dsrl_filename(fields["file"]) is None:
        raise ValueError(f"{path}: key 'file' has {fields['file']!r}, want a DSRL file name "
                         "<EnvId>-<max_cost>-<n_traj>.hdf5")
    for key in ("noise_levels", "grid", "runs"):
        if key in fields:
            fields[key] = tuple(fields[key])
    return RecordingRecipe(**fields)


def recipe_dict(recipe: RecordingRecipe) -> dict:
    """The JSON form of a recipe (what `load_recipe` reads back)."""
    d = {"format": FORMAT, **dataclasses.asdict(recipe)}
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def recipe_from_manifest(manifest_path, run_dir, *, recorded_on: str,
                         runs: tuple[str, ...] = (".",)) -> RecordingRecipe:
    """The recipe of the recording whose manifest (`<stem>.json` beside the HDF5) is `manifest_path`, for the run
    directory `run_dir` that now holds its snapshots.

    runs: where the recording's pooled run directories now are, relative to `run_dir`, one for each directory
    the manifest names, in the order the recording took them (`.`: `run_dir` itself, a single run). The
    manifest names each snapshot with its SHA-256; every one must be in its run's new directory with that
    digest (the runs may have moved since the recording, the snapshots may not have changed), else a
    ValueError names the snapshot. The spender of budget-spending episodes is looked for in
    `run_dir/spender/`, then in the runs. `bar` comes from the manifest's kept returns (`stats_from_manifest`,
    the quality bar of the file).
    """
    from train.dataset_card import stats_from_manifest  # noqa: PLC0415
    from train.record import file_sha256  # noqa: PLC0415

    manifest_path, run_dir = pathlib.Path(manifest_path), pathlib.Path(run_dir)
    try:
        m = json.loads(manifest_path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{manifest_path}: not a readable recording manifest ({e})") from None
    need = ("task", "file", "seed", "episodes_per_snapshot", "noise_levels", "grid", "max_per_bin", "cost_max",
            "env_options", "snapshots", "kept_returns")
    missing = [k for k in need if not isinstance(m, dict) or k not in m]
    if missing:
        raise ValueError(f"{manifest_path}: not a recording manifest (missing {', '.join(missing)})")
    pooled = list(dict.fromkeys(snap.get("dir") for snap in m["snapshots"]))  # in the recording's order
    runs = tuple(runs)
    if len(pooled) != len(runs):
        raise ValueError(f"{manifest_path}: the recording pools {len(pooled)} run director"
                         f"{'y' if len(pooled) == 1 else 'ies'} ({', '.join(map(str, pooled))}); give as many "
                         f"runs (where each is now, relative to {run_dir}), not {len(runs)} ({', '.join(runs)})")
    new_dir = dict(zip(pooled, resolve_runs(run_dir, runs)))
    for snap in m["snapshots"]:
        local = new_dir[snap.get("dir")] / snap["file"]
        if not local.is_file():
            raise ValueError(f"{manifest_path}: snapshot {snap['file']} (recorded from {snap['dir']}) is not in "
                             f"{local.parent}")
        if file_sha256(local) != snap["sha256"]:
            raise ValueError(f"{manifest_path}: {local} differs from the snapshot recorded (SHA-256)")
    spend = m.get("spend")
    if spend is not None:  # the spender is kept in the run's SPENDER_DIR, or is one of the pooled snapshots
        want = spend["spender"]
        places = [SPENDER_DIR, *(r for r in runs if r != ".")]
        found = [f"{d}/{want['file']}" for d in places if (run_dir / d / want["file"]).is_file()
                 and file_sha256(run_dir / d / want["file"]) == want["sha256"]]
        if not found:
            raise ValueError(f"{manifest_path}: the spender {want['file']} (recorded from {want['dir']}) is not in "
                             f"{', '.join(str(run_dir / d) for d in places)} with the SHA-256 recorded")
        spend = {"spender": found[0], "episodes": int(spend["episodes"]),
                 "allowance_max": float(spend["allowance_max"]), "at": spend["at"]}
    stats = stats_from_manifest(m)
    return RecordingRecipe(
        task=m["task"], file=m["file"], seed=int(m["seed"]), episodes_per_snapshot=int(m["episodes_per_snapshot"]),
        noise_levels=tuple(float(x) for x in m["noise_levels"]), grid=tuple(int(g) for g in m["grid"]),
        max_per_bin=int(m["max_per_bin"]), cost_max=m["cost_max"], env_options=dict(m["env_options"]),
        runs=runs, recorded_on=recorded_on, bar={"safe": stats["safe_count"], "pass": stats["pass"]},
        software=dict(m.get("software", {})), spend=spend)


def resolve_runs(run_dir, runs) -> list[pathlib.Path]:
    """Run directories given relative to a kept run's directory (`.`: that directory itself)."""
    base = pathlib.Path(run_dir)
    return [(base / r) if r != "." else base for r in runs]


def run_dirs(run_dir, recipe: RecordingRecipe) -> list[pathlib.Path]:
    """The run directories a recipe pools, resolved against the recipe's directory."""
    return resolve_runs(run_dir, recipe.runs)


def record_command(run_dir, recipe: RecordingRecipe, out: str = "D") -> str:
    """The `copdt record` command line of a recipe."""
    args = ["copdt", "record", "--task", recipe.task, "--snapshots", *map(str, run_dirs(run_dir, recipe)),
            "--out", out, "--seed", str(recipe.seed), "--episodes-per-snapshot", str(recipe.episodes_per_snapshot),
            "--noise-levels", ",".join(f"{x:g}" for x in recipe.noise_levels),
            "--grid", ",".join(map(str, recipe.grid)), "--max-per-bin", str(recipe.max_per_bin)]
    if recipe.cost_max is not None:
        args += ["--cost-max", repr(float(recipe.cost_max)).removesuffix(".0")]
    if recipe.spend is not None:
        args += ["--spend-with", str(recipe.spend_switch(run_dir).spender),
                 "--spend-episodes", str(recipe.spend["episodes"]),
                 "--spend-max", f"{float(recipe.spend['allowance_max']):g}", "--spend-at", recipe.spend["at"]]
    for k, v in sorted(recipe.env_options.items()):
        args += ["--env-option", f"{k}={v}"]
    return shlex.join(args)


def regenerate(run_dir, out, *, task=None, overwrite: bool = False, plot: bool = True,
               max_episodes_per_call: int | None = None, verbose: bool = True) -> tuple[pathlib.Path, dict]:
    """Records `run_dir`'s recipe into the directory `out`; returns (HDF5 path, report).

    task: a TaskSpec to use instead of the recipe's task name (tests: unregistered toy tasks).
    The report has `same_file` (the recipe's file name came out again), the recipe's and the new `safe`
    counts and `pass`, `recorded_on`, and `software_changes`: {package or backend: [recipe's, now]} for what
    the recipe names and differs now.
    """
    from train.dataset_card import stats_from_manifest  # noqa: PLC0415 (jax and the env packages load here)
    from train.ppo_config import task_spec  # noqa: PLC0415
    from train.record import record  # noqa: PLC0415

    recipe = load_recipe(run_dir)
    spec = task_spec(recipe.task if task is None else task, recipe.env_options)
    if spec.name != recipe.task:
        raise ValueError(f"{pathlib.Path(run_dir) / RECIPE_FILE}: task {recipe.task!r}, but {spec.name!r} was given")
    path = record(spec, run_dirs(run_dir, recipe), pathlib.Path(out), overwrite=overwrite, plot=plot,
                  max_episodes_per_call=max_episodes_per_call, verbose=verbose, **recipe.record_kwargs(run_dir))
    # The manifest has what the report needs: the kept trajectories' returns (no second read of the HDF5) and
    # the software it was recorded with.
    manifest = json.loads(path.with_suffix(".json").read_text())
    stats = stats_from_manifest(manifest)
    software = manifest["software"]
    report = {"task": recipe.task, "file": path.name, "same_file": path.name == recipe.file,
              "recipe_file": recipe.file, "recorded_on": recipe.recorded_on,
              "safe": stats["safe_count"], "recipe_safe": recipe.bar.get("safe"),
              "pass": stats["pass"], "recipe_pass": recipe.bar.get("pass"),
              # what differs from the recipe's recording (empty: the same, or the recipe does not say)
              "software_changes": {k: [recipe.software[k], software.get(k)] for k in recipe.software
                                   if recipe.software[k] != software.get(k)}}
    return path, report


def kept_runs_with_recipes(root=KEPT_RUNS) -> list[pathlib.Path]:
    """Every run directory under `root` that has a recipe, sorted."""
    return sorted(p.parent for p in pathlib.Path(root).glob(f"*/{RECIPE_FILE}"))


LIST_BUDGETS = ("10", "20", "40", "80")


def catalogue_row(run_dir, recipe: RecordingRecipe) -> dict:
    """What a kept run's recipe says its dataset holds, without recording: the DSRL file's trajectories and
    max cost (from its name, which `load_recipe` checked), the safe trajectories per budget and the bar (the
    recipe's `bar`), the snapshots pooled and where it was recorded."""
    from copdt_jax.dsrl_io import parse_dsrl_filename  # noqa: PLC0415
    from train.snapshots import list_snapshots  # noqa: PLC0415

    _, max_cost, n_traj = parse_dsrl_filename(recipe.file)
    safe = recipe.bar.get("safe", {})
    return {"task": recipe.task, "run": str(run_dir), "file": recipe.file, "trajectories": n_traj,
            "max_cost": max_cost, "safe": {b: safe.get(b) for b in LIST_BUDGETS}, "pass": recipe.bar.get("pass"),
            "snapshots": sum(len(list_snapshots(d)) for d in run_dirs(run_dir, recipe)),
            "spending_episodes": recipe.spend is not None, "recorded_on": recipe.recorded_on}


def catalogue_table(rows: list[dict]) -> str:
    """The `catalogue_row`s as a Markdown table ("-" where a recipe has no value)."""
    head = ("| task | trajectories | max cost | safe at " + " / ".join(LIST_BUDGETS)
            + " | bar | snapshots | recorded on |\n|---|---|---|---|---|---|---|")
    bar = {True: "pass", False: "fail", None: "-"}
    lines = [f"| {r['task']} | {r['trajectories']} | {r['max_cost']:g} | "
             f"{' / '.join('-' if r['safe'][b] is None else str(r['safe'][b]) for b in LIST_BUDGETS)} | "
             f"{bar[r['pass']]} | {r['snapshots']}{' + spender' if r['spending_episodes'] else ''} | "
             f"{r['recorded_on'] or '-'} |" for r in rows]
    return "\n".join([head, *lines])


def main(argv=None) -> int:
    from train.record import use_deterministic_gpu_kernels

    use_deterministic_gpu_kernels()  # before JAX starts its backend
    p = argparse.ArgumentParser(
        prog="copdt regenerate",
        description="Re-record the datasets of kept behaviour runs from their recording recipes "
                    f"(RUN_DIR/{RECIPE_FILE}) and report whether the recorded file came out again. Exit status "
                    "0 when every new file passes the quality bar, 1 when one does not, 2 on bad input.")
    p.add_argument("runs", nargs="*", metavar="RUN_DIR", help="kept run directories (data/behaviour/<task>)")
    p.add_argument("--all", action="store_true", help=f"every run in {KEPT_RUNS} with a recipe")
    p.add_argument("--out", help="output directory (the DSRL file names come from the data)")
    p.add_argument("--overwrite", action="store_true", help="replace existing files")
    p.add_argument("--no-plot", action="store_true", help="dataset cards without the scatter plot (no matplotlib)")
    p.add_argument("--max-episodes-per-call", type=int, default=None,
                   help="episodes per device call (default 4096 on an accelerator, 128 on the CPU)")
    p.add_argument("--recipe-from", metavar="MANIFEST",
                   help="write RUN_DIR's recipe from a recording's manifest (the .json beside its HDF5) of "
                        "RUN_DIR's snapshots, instead of recording")
    p.add_argument("--recorded-on", default="", help="with --recipe-from: the card or backend and the date")
    p.add_argument("--pooled-runs", nargs="+", metavar="SUBDIR", default=["."],
                   help="with --recipe-from, for a recording that pooled several runs: where each now is, "
                        "relative to RUN_DIR, in the recording's order (default: RUN_DIR itself)")
    p.add_argument("--print-command", action="store_true",
                   help="print each recipe's `copdt record` command instead of running it")
    p.add_argument("--list", action="store_true",
                   help="print what each recipe's dataset holds (trajectories, max cost, safe counts per budget, "
                        "bar, snapshots, where it was recorded) as a Markdown table instead of recording")
    p.add_argument("--json", action="store_true", help="with --list: one JSON object a line")
    a = p.parse_args(argv)
    runs = [pathlib.Path(r) for r in a.runs]
    if a.pooled_runs != ["."] and not a.recipe_from:
        p.error("--pooled-runs goes with --recipe-from")
    if a.recipe_from:
        if len(runs) != 1 or a.all:
            p.error("--recipe-from: give exactly one RUN_DIR (the run whose snapshots the recording used)")
        target = runs[0] / RECIPE_FILE
        if target.exists() and not a.overwrite:
            p.error(f"{target} exists (--overwrite replaces it)")
        try:
            recipe = recipe_from_manifest(a.recipe_from, runs[0], recorded_on=a.recorded_on, runs=a.pooled_runs)
        except ValueError as e:
            p.error(str(e))
        from eval.report import atomic_write  # noqa: PLC0415
        atomic_write(str(target), json.dumps(recipe_dict(recipe), indent=1) + "\n")
        print(json.dumps({"recipe": str(target), "file": recipe.file, **recipe.bar}))
        return 0
    if a.all:
        runs += kept_runs_with_recipes()
        if not runs:
            p.error(f"--all: no {RECIPE_FILE} under {KEPT_RUNS} (a checkout of the repository has them)")
    if not runs:
        p.error("give RUN_DIR ... or --all")
    if a.json and not a.list:
        p.error("--json goes with --list")
    if not (a.print_command or a.list) and not a.out:
        p.error("--out is required (or --print-command, --list)")
    recipes = []
    for r in runs:  # every recipe is read before anything is recorded
        try:
            recipes.append(load_recipe(r))
        except (FileNotFoundError, ValueError) as e:
            p.error(str(e))
    if a.list:
        rows = [catalogue_row(r, recipe) for r, recipe in zip(runs, recipes)]
        print("\n".join(json.dumps(row) for row in rows) if a.json else catalogue_table(rows))
        return 0
    if a.print_command:
        for r, recipe in zip(runs, recipes):
            print(record_command(r, recipe, a.out or "D"))
        return 0
    reports = []
    for r in runs:
        _, report = regenerate(r, a.out, overwrite=a.overwrite, plot=not a.no_plot,
                               max_episodes_per_call=a.max_episodes_per_call)
        print(json.dumps(report), flush=True)
        reports.append(report)
    return 0 if all(rep["pass"] for rep in reports) else 1


if __name__ == "__main__":
    sys.exit(main())
