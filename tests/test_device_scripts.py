"""The GPU-box scripts check every item before anything trains or records: a bad item ends the call in
seconds with a message that names it, instead of after minutes of device time (benchmarks/device_*.sh)."""
import pathlib
import shutil
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
RUN = "data/behaviour/AntVelocityV1"  # a kept run: has config.json and snapshots
SPENDER = f"{RUN}/spender/snapshot_0000230.npz"

pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


def _run(script, *items, cwd):
    return subprocess.run(["bash", str(ROOT / "benchmarks" / script), *items], cwd=cwd, capture_output=True,
                          text=True, timeout=60, env={"PATH": "/usr/bin:/bin", "OUT": str(cwd)})


@pytest.mark.parametrize("items, message", [
    ((), "no items"),
    (("AntVelocityV1:ten:10:RUN",), "is not TASK:EPISODES_PER_SNAPSHOT:MAX_PER_BIN:RUN_DIR"),
    (("AntVelocityV1:10:10:RUN:missing.npz",), "INIT missing.npz is not a file"),
    # an item that borrows a runner nobody trains, or one that borrows in turn
    (("AntVelocityV0:10:10:RUN:@AntVelocityV1",), "no item of task AntVelocityV1 trains a runner"),
    (("AntVelocityV0:10:10:RUN:@AntVelocityV2", "AntVelocityV2:10:10:RUN:@AntVelocityV0"),
     "no item of task AntVelocityV2 trains a runner"),
])
def test_device_spend_rejects_bad_items_before_training(tmp_path, items, message):
    out = _run("device_spend.sh", *(i.replace("RUN", str(ROOT / RUN)) for i in items), cwd=tmp_path)
    assert out.returncode == 2, out.stdout + out.stderr
    assert message in out.stdout
    assert list(tmp_path.iterdir()) == []  # no logs/, no runs: nothing started


@pytest.mark.parametrize("item, message", [
    ("AntVelocityV1:10:10:RUN:missing.npz", "spender missing.npz is not a file"),
    ("AntVelocityV1:10:10:RUN,/nonexistent", "/nonexistent is not a behaviour run (no config.json)"),
    ("AntVelocityV1:10:10", "is not TASK:EPISODES_PER_SNAPSHOT:MAX_PER_BIN:RUN_DIR"),
])
def test_device_rerecord_rejects_bad_items_before_recording(tmp_path, item, message):
    item = item.replace("RUN", str(ROOT / RUN))
    out = _run("device_rerecord.sh", item, f"AntVelocityV0:10:10:{ROOT / RUN}:{ROOT / SPENDER}", cwd=tmp_path)
    assert out.returncode == 2, out.stdout + out.stderr
    assert message in out.stdout
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("items, env, message", [
    ((), {}, "no items"),
    (("m30k",), {}, "item 'm30k' is not NAME=TRAIN_ARGS"),
    (("a b=--steps-scale 1",), {}, "is not NAME=TRAIN_ARGS"),
    (("a=--steps-scale 1", "a=--steps-scale 2"), {}, "run name 'a' given twice"),
    (("a=--steps-scale 1",), {"DATA": "/nonexistent.hdf5"}, "DATA /nonexistent.hdf5 does not exist"),
    (("a=--steps-scale 1",), {"DEADLINE": "100", "TRAIN_LIMIT": "200"}, "TRAIN_LIMIT 200 is not in 1..DEADLINE"),
    (("a=--steps-scale 1",), {"REGENERATE": "data/behaviour/PointCircle1 data/bundled"},
     "REGENERATE data/bundled is not a kept run (no data/bundled/recording.json)"),
])
def test_device_copdt_rejects_bad_items_before_training(tmp_path, items, env, message):
    runs = tmp_path / "runs"
    out = subprocess.run(["bash", str(ROOT / "benchmarks" / "device_copdt.sh"), *items], cwd=ROOT, capture_output=True,
                         text=True, timeout=60, env={"PATH": "/usr/bin:/bin", "OUT": str(tmp_path), "RUNS": str(runs), **env})
    assert out.returncode == 2, out.stdout + out.stderr
    assert message in out.stdout
    assert list(tmp_path.iterdir()) == []


def test_device_copdt_trains_evaluates_and_packs_each_run(tmp_path):
    """A smoke-scale run on the CPU: its model and eval reports come back in the tarball, without checkpoints,
    and the printed summary holds its cost and reward per budget (one run: the loop is the same for each; a
    "NAME=bc-safe ..." item passed here once, 46 s more in CI, and was left out to keep the suite short)."""
    import os
    import sys
    import tarfile

    data = next((ROOT / "data" / "bundled").glob("OfflineSwimmerVelocityGymnasium-v1-*.hdf5"))
    env = {**os.environ, "OUT": str(tmp_path), "RUNS": str(tmp_path / "copdt_runs"), "PYTHON": sys.executable,
           "DATA": str(data), "DEADLINE": "500", "EVAL_ARGS": "--episodes 1 --seeds 0 --episode-length 5 --budgets 10 40"}
    out = subprocess.run(["bash", str(ROOT / "benchmarks" / "device_copdt.sh"), "s1=--steps-scale 0.001 --set dt.batch_size=8"],
                         cwd=ROOT, capture_output=True, text=True, timeout=560, env=env)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    names = tarfile.open(tmp_path / "copdt.tar.gz").getnames()
    assert "copdt_runs/s1/model" in names and "copdt_runs/s1/eval/summary.json" in names
    assert "copdt_runs/s1.log" in names and not [n for n in names if "/checkpoints" in n]
    assert "== s1: --steps-scale 0.001 --set dt.batch_size=8" in out.stdout
    assert "| SwimmerVelocityV1 | 10 | " in out.stdout and "| SwimmerVelocityV1 | 40 | " in out.stdout  # per budget


@pytest.mark.parametrize("script, deadline", [
    ("device_record.sh", "592"), ("device_rerecord.sh", "ten"), ("device_spend.sh", "590"), ("device_copdt.sh", "581"),
])
def test_device_scripts_refuse_a_deadline_that_leaves_no_time_to_pack(tmp_path, script, deadline):
    """With CALL_LIMIT 600 (the device tool's) and PACK_MARGIN 20 a DEADLINE past 580 s is refused before
    anything starts: the packing after the deadline has to end within the call (benchmarks/deadline.sh)."""
    env = {"PATH": "/usr/bin:/bin", "OUT": str(tmp_path), "DEADLINE": deadline, "RUNS": str(tmp_path / "runs")}
    out = subprocess.run(["bash", str(ROOT / "benchmarks" / script), "AntVelocityV1"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode == 2, out.stdout + out.stderr
    assert f"{script}: DEADLINE {deadline} is not a whole number of seconds up to 580" in out.stdout
    assert list(tmp_path.iterdir()) == []


def test_check_deadline_passes_the_last_second_that_leaves_time_to_pack():
    ok = subprocess.run(["bash", "-c", f"source {ROOT / 'benchmarks' / 'deadline.sh'}; check_deadline s 580 && "
                         "CALL_LIMIT=900 check_deadline s 880 && echo fine"], capture_output=True, text=True, timeout=60)
    assert ok.stdout.strip() == "fine", ok.stdout + ok.stderr
