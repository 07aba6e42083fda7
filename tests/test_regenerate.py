"""Recording recipes (train.regenerate): regeneration equals the recording it describes, recipe validation,
the `copdt record` line of a recipe, and the recipes of the kept runs in data/behaviour."""

import dataclasses
import json
import os
import pathlib

import jax
import numpy as np
import pytest

import envs
from _toy_env import toy_spec, write_toy_snapshots
from copdt_jax import dsrl_io
from train import regenerate as rg
from train import scripted
from train.record import record
from train.snapshots import list_snapshots

ROOT = pathlib.Path(__file__).resolve().parents[1]
SPEC = toy_spec(episode_length=10, name="ToyRecipe")
SETTINGS = dict(seed=3, episodes_per_snapshot=6, noise_levels=(0.0, 0.4), grid=(4, 4), max_per_bin=5)


def _write_recipe(run_dir, **fields):
    recipe = rg.RecordingRecipe(task=SPEC.name, **fields)
    (pathlib.Path(run_dir) / rg.RECIPE_FILE).write_text(json.dumps(rg.recipe_dict(recipe)))
    return recipe


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    """A toy run with a recipe, and the direct recording the recipe describes."""
    run = write_toy_snapshots(tmp_path_factory.mktemp("run"), SPEC)
    direct = record(SPEC, run, tmp_path_factory.mktemp("direct"), card=False, verbose=False, **SETTINGS)
    software = json.loads(direct.with_suffix(".json").read_text())["software"]
    _write_recipe(run, file=direct.name, bar={"safe": {"10": 1}, "pass": False}, recorded_on="this test",
                  software=software, **SETTINGS)
    return run, direct


def test_regenerate_equals_the_recording_its_recipe_describes(toy_run, tmp_path):
    run, direct = toy_run
    path, report = rg.regenerate(run, tmp_path, task=SPEC, plot=False, verbose=False)
    assert path.name == direct.name and report["same_file"] and report["recipe_file"] == direct.name
    a, _ = dsrl_io.read_dataset(direct, obs_dim=2, act_dim=2)
    b, _ = dsrl_io.read_dataset(path, obs_dim=2, act_dim=2)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert json.loads(direct.with_suffix(".json").read_text())["kept"] == \
        json.loads(path.with_suffix(".json").read_text())["kept"]
    assert (report["recipe_safe"], report["recorded_on"], report["software_changes"]) == ({"10": 1}, "this test", {})
    # A second regeneration into the same place refuses and leaves the first file as it was.
    before = path.read_bytes()
    with pytest.raises(FileExistsError):
        rg.regenerate(run, tmp_path, task=SPEC, plot=False, verbose=False)
    assert path.read_bytes() == before


def test_regenerate_reports_a_different_file(toy_run, tmp_path):
    run, _ = toy_run
    other = tmp_path / "run"
    other.mkdir()
    for p in list_snapshots(run):
        for f in (p, p.with_suffix(".json")):
            (other / f.name).write_bytes(f.read_bytes())
    _write_recipe(other, file="OfflineToyRecipeGymnasium-v0-1-1.hdf5", software={"jax": "0.0.1"}, **SETTINGS)
    _, report = rg.regenerate(other, tmp_path / "out", task=SPEC, plot=False, verbose=False)
    assert not report["same_file"]
    assert report["software_changes"] == {"jax": ["0.0.1", jax.__version__]}
    with pytest.raises(ValueError, match="task 'ToyRecipe', but 'Other' was given"):
        rg.regenerate(other, tmp_path / "out2", task=dataclasses.replace(SPEC, name="Other"), verbose=False)


@pytest.mark.parametrize("content,match", [
    (None, "no recording recipe"),
    ("[1, 2]", "not a recording recipe"),
    ('{"format": "other/1", "task": "T", "file": "f"}', "format 'other/1'"),
    ('{"format": "copdt-recording-recipe/1", "task": "T"}', "key 'file' is missing"),
    ('{"format": "copdt-recording-recipe/1", "task": "T", "file": "f", "episodes": 3}', "unknown key 'episodes'"),
    ('{"format": "copdt-recording-recipe/1", "task": "T", "file": "f", "seed": "0"}', "key 'seed' has '0'"),
    ('{"format": "copdt-recording-recipe/1", "task": "T", "file": "f", "seed": true}', "key 'seed' has True"),
    ('{"format": "copdt-recording-recipe/1", "task": "T", "file": "f", "grid": [60]}', "key 'grid' has"),
    ("{not json", "not JSON"),
    ('{"format": "copdt-recording-recipe/1", "task": "T", "file": "f", "noise_levels": [-1]}', "'noise_levels' has"),
    ('{"format": "copdt-recording-recipe/1", "task": "T", "file": "f", "runs": []}', "key 'runs' has"),
])
def test_load_recipe_names_the_file_and_the_key(tmp_path, content, match):
    if content is not None:
        (tmp_path / rg.RECIPE_FILE).write_text(content)
    with pytest.raises((ValueError, FileNotFoundError), match=match) as e:
        rg.load_recipe(tmp_path)
    assert str(tmp_path / rg.RECIPE_FILE) in str(e.value)


def test_record_command_of_a_recipe():
    recipe = rg.RecordingRecipe(task="PointGoal2", file="f.hdf5", episodes_per_snapshot=16, max_per_bin=20,
                                noise_levels=(0.0, 0.1, 0.2), cost_max=300.0, env_options={"solver": "cg"},
                                runs=(".", "../other"))
    assert rg.record_command("data/behaviour/PointGoal2", recipe, "out") == (
        "copdt record --task PointGoal2 --snapshots data/behaviour/PointGoal2 data/behaviour/PointGoal2/../other "
        "--out out --seed 0 --episodes-per-snapshot 16 --noise-levels 0,0.1,0.2 --grid 60,50 --max-per-bin 20 "
        "--cost-max 300 --env-option solver=cg")


def test_cli_checks_every_recipe_before_recording(toy_run, tmp_path, capsys):
    run, _ = toy_run
    with pytest.raises(SystemExit) as e:
        rg.main([str(run), str(tmp_path / "no_recipe"), "--out", str(tmp_path / "out")])
    assert e.value.code == 2 and "no recording recipe" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    with pytest.raises(SystemExit):
        rg.main([str(run)])  # neither --out nor --print-command


def test_list_reports_what_each_recipe_wrote_without_recording(toy_run, tmp_path, capsys):
    run, direct = toy_run
    _, max_cost, n_traj = dsrl_io.parse_dsrl_filename(direct.name)
    spent = tmp_path / "spent"  # a second run: another recipe, one with budget-spending episodes
    write_toy_snapshots(spent, SPEC)
    _write_recipe(spent, file="OfflineToyRecipe-v0-12.5-7.hdf5", bar={"safe": {"10": 3, "80": 7}, "pass": True},
                  spend={"spender": "snapshot_0000000.npz", "episodes": 2, "allowance_max": 50.0, "at": "end"})
    assert rg.main([str(run), str(spent), "--list", "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    snapshots = len(list_snapshots(run))
    assert rows[0] == {"task": SPEC.name, "run": str(run), "file": direct.name, "trajectories": n_traj,
                       "max_cost": max_cost, "safe": {"10": 1, "20": None, "40": None, "80": None}, "pass": False,
                       "snapshots": snapshots, "spending_episodes": False, "recorded_on": "this test"}
    assert rows[1]["trajectories"] == 7 and rows[1]["max_cost"] == 12.5 and rows[1]["spending_episodes"]
    assert rg.main([str(run), str(spent), "--list"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].startswith("| task | trajectories | max cost | safe at 10 / 20 / 40 / 80 |") and len(table) == 4
    assert table[2] == f"| {SPEC.name} | {n_traj} | {max_cost:g} | 1 / - / - / - | fail | {snapshots} | this test |"
    assert table[3] == f"| {SPEC.name} | 7 | 12.5 | 3 / - / - / 7 | pass | {snapshots} + spender | - |"
    _write_recipe(spent, file="not-a-dsrl-name.hdf5")
    with pytest.raises(SystemExit) as e:
        rg.main([str(spent), "--list"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "key 'file' has 'not-a-dsrl-name.hdf5'" in err and str(spent) in err
    with pytest.raises(SystemExit):
        rg.main([str(run), "--json"])  # --json without --list


def test_recipe_from_a_recordings_manifest_regenerates_that_recording(toy_run, tmp_path, capsys):
    run, direct = toy_run
    moved = tmp_path / "moved"  # the run moved after its recording (data/behaviour-partial -> data/behaviour)
    moved.mkdir()
    for f in run.glob("snapshot_*"):
        (moved / f.name).write_bytes(f.read_bytes())
    manifest = direct.with_suffix(".json")
    assert rg.main([str(moved), "--recipe-from", str(manifest), "--recorded-on", "toy, today"]) == 0
    recipe = rg.load_recipe(moved)
    m = json.loads(manifest.read_text())
    assert (recipe.file, recipe.seed, recipe.episodes_per_snapshot, recipe.noise_levels, recipe.grid,
            recipe.max_per_bin, recipe.runs, recipe.recorded_on) == (
        direct.name, 3, 6, (0.0, 0.4), (4, 4), 5, (".",), "toy, today")
    # The bar is the file's: safe counts of its kept cost returns, counted here by hand.
    crets = np.array([r[1] for r in m["kept_returns"]])
    assert recipe.bar["safe"] == {str(b): int((crets <= b).sum()) for b in (10, 20, 40, 80)}
    path, report = rg.regenerate(moved, tmp_path / "out", task=SPEC, plot=False, verbose=False)
    assert report["same_file"] and report["safe"] == recipe.bar["safe"] and report["software_changes"] == {}
    # An existing recipe stays unless --overwrite; a changed snapshot is refused, naming it.
    before = (moved / rg.RECIPE_FILE).read_text()
    with pytest.raises(SystemExit):
        rg.main([str(moved), "--recipe-from", str(manifest)])
    assert "exists" in capsys.readouterr().err and (moved / rg.RECIPE_FILE).read_text() == before
    snap = sorted(moved.glob("snapshot_*.npz"))[-1]
    snap.write_bytes(snap.read_bytes() + b"x")
    with pytest.raises(ValueError, match=snap.name + " differs"):
        rg.recipe_from_manifest(manifest, moved, recorded_on="")
    snap.unlink()
    with pytest.raises(ValueError, match=snap.name + r" \(recorded from .*\) is not in"):
        rg.recipe_from_manifest(manifest, moved, recorded_on="")
    pooled = tmp_path / "pooled.json"
    pooled.write_text(json.dumps({**m, "snapshots": m["snapshots"] + [{**m["snapshots"][0], "dir": "/elsewhere"}]}))
    with pytest.raises(ValueError, match="pools 2 run directories .* give as many runs .* not 1"):
        rg.recipe_from_manifest(pooled, moved, recorded_on="")


def test_recipe_from_a_pooled_recording_names_each_run_and_regenerates_it(tmp_path, capsys):
    """A recording that pooled two runs, with budget-spending episodes whose spender is one of the pooled
    snapshots (PointPush1's layout): the recipe maps each recorded run to its new subdirectory, finds the spender
    there, and regenerates the same kept trajectories."""
    from train.record import SpendSwitch

    first, second = write_toy_snapshots(tmp_path / "a", SPEC), write_toy_snapshots(tmp_path / "b", SPEC, n=2)
    spend = SpendSwitch(first / "snapshot_0000020.npz", episodes=2, allowance_max=5.0, at="start")
    direct = record(SPEC, [first, second], tmp_path / "direct", card=False, verbose=False, spend=spend, **SETTINGS)
    manifest = direct.with_suffix(".json")
    kept = tmp_path / "kept"  # both runs moved under one kept directory, under new names
    for src, name in ((first, "run1"), (second, "run2")):
        (kept / name).mkdir(parents=True)
        for f in src.glob("snapshot_*"):
            (kept / name / f.name).write_bytes(f.read_bytes())
    with pytest.raises(ValueError, match=r"pools 2 run directories .* not 1 \(\.\)"):
        rg.recipe_from_manifest(manifest, kept, recorded_on="")
    with pytest.raises(ValueError, match="snapshot_0000020.npz .* is not in .*run2"):  # the runs swapped
        rg.recipe_from_manifest(manifest, kept, recorded_on="", runs=("run2", "run1"))
    with pytest.raises(SystemExit):
        rg.main([str(kept), "--list", "--pooled-runs", "run1", "run2"])  # --pooled-runs without --recipe-from
    assert "--pooled-runs goes with --recipe-from" in capsys.readouterr().err
    assert rg.main([str(kept), "--recipe-from", str(manifest), "--pooled-runs", "run1", "run2"]) == 0
    recipe = rg.load_recipe(kept)
    assert recipe.runs == ("run1", "run2") and recipe.spend == {
        "spender": "run1/snapshot_0000020.npz", "episodes": 2, "allowance_max": 5.0, "at": "start"}
    capsys.readouterr()
    assert rg.main([str(kept), "--list", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["snapshots"] == 5
    path, report = rg.regenerate(kept, tmp_path / "again", task=SPEC, plot=False, verbose=False)
    assert report["same_file"] and report["safe"] == recipe.bar["safe"]
    assert json.loads(manifest.read_text())["kept_returns"] == json.loads(path.with_suffix(".json").read_text())["kept_returns"]


# ------------------------------------------------------------------------ the recipes of data/behaviour
def test_every_kept_run_has_a_recipe_consistent_with_its_snapshots(capsys):
    behaviour = ROOT / "data" / "behaviour"
    runs = rg.kept_runs_with_recipes(behaviour)
    assert [r.name for r in runs] == sorted(d.name for d in behaviour.iterdir() if d.is_dir())
    for run in runs:
        recipe = rg.load_recipe(run)
        spec = envs.spec(recipe.task)
        assert recipe.task == run.name and recipe.bar["pass"], run
        env_id, _, kept = dsrl_io.parse_dsrl_filename(recipe.file)
        assert env_id == scripted.dsrl_env_id(spec), recipe.file
        # The file's trajectories are a subset of the episodes rolled out, and hold the recorded safe counts.
        spending = 0 if recipe.spend is None else recipe.spend["episodes"]  # budget-spending episodes
        if recipe.spend is not None:
            assert recipe.spend_switch(run).spender.is_file(), recipe.spend
        snapshots = rg.catalogue_row(run, recipe)["snapshots"]  # over every run pooled (PointPush1: two)
        rolled_out = snapshots * len(recipe.noise_levels) * (recipe.episodes_per_snapshot + spending)
        assert max(recipe.bar["safe"].values()) <= kept <= rolled_out, (recipe.file, rolled_out)
    assert rg.main(["--all", "--print-command"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == len(runs)
    assert rg.main(["--all", "--list", "--json"]) == 0
    listed = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["task"] for r in listed] == [r.name for r in runs] and all(r["pass"] for r in listed)
    assert all(r["snapshots"] >= 1 and r["trajectories"] >= max(r["safe"].values()) for r in listed)
    assert ("copdt record --task PointGoal2 --snapshots " + str(ROOT / "data/behaviour/PointGoal2") + " --out D "
            "--seed 0 --episodes-per-snapshot 16 --noise-levels 0,0.2 --grid 60,50 --max-per-bin 20") in lines


def test_copdt_regenerate_is_the_module(capsys):
    from train import cli
    assert cli.main(["--no-compile-cache", "regenerate", "--all", "--print-command"]) == 0
    assert capsys.readouterr().out.count("copdt record --task ") == len(rg.kept_runs_with_recipes()) == 25


@pytest.mark.parametrize("flags, expected", [
    ("", "--xla_gpu_deterministic_ops=true"),
    ("--xla_force_host_platform_device_count=2", "--xla_force_host_platform_device_count=2 --xla_gpu_deterministic_ops=true"),
    ("--xla_gpu_deterministic_ops=false --foo=1", "--xla_gpu_deterministic_ops=false --foo=1"),  # the user's choice wins
    ("--xla_gpu_deterministic_ops=true", "--xla_gpu_deterministic_ops=true"),  # not added twice
])
def test_deterministic_gpu_flag_is_added_once_and_never_overrides(flags, expected):
    from train.record import with_deterministic_gpu
    assert with_deterministic_gpu(flags) == expected
    assert with_deterministic_gpu(with_deterministic_gpu(flags)) == expected


@pytest.mark.parametrize("command", ["regenerate", "record"])
def test_recording_commands_ask_xla_for_deterministic_gpu_kernels(command, monkeypatch, capsys):
    """Without the flag, two H200 regenerations of PointCircle1 in one call kept 809 and 807 trajectories;
    with it both wrote the same file (docs/datasets.md). The commands set it before anything starts JAX."""
    from train import record as rec
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/nonexistent-unused")
    if command == "regenerate":
        assert rg.main([str(ROOT / "data/behaviour/PointCircle1"), "--print-command"]) == 0
    else:
        with pytest.raises(SystemExit):  # a bad task ends it after the flag is set
            rec.main(["--task", "NoSuchTask", "--snapshots", "x", "--out", "y"])
    assert os.environ["XLA_FLAGS"] == "--xla_dump_to=/nonexistent-unused --xla_gpu_deterministic_ops=true"
