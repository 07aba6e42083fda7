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
