"""Strip test data out of the wheels carried to the GPU box, so that they fit beside the repository.

    python benchmarks/slim_wheels.py .whl-gpu        # rewrites the wheels in place, prints one JSON line each

The device tool moves at most 64 MiB per call: the tracked tree (44 MB with the bundled data and the kept
behaviour runs) plus the carried wheel folder. The mujoco-mjx wheel is 7.3 MB, and 6.6 MB of it are the
meshes and textures under `mujoco/mjx/test_data/` that only MJX's own tests read. This script removes every
member under a `test_data/` or `testdata/` folder from each wheel in the folder. It also drops those
members' lines from the wheel's RECORD, so that pip installs the slimmed wheel without complaint.
Each wheel is rewritten to a temporary file and renamed over the original, so an interrupted run leaves
every wheel whole. A wheel with nothing to strip is left untouched.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import zipfile

TEST_DIRS = ("test_data/", "testdata/")


def _is_test_member(name: str) -> bool:
    return any(f"/{d}" in f"/{name}" for d in TEST_DIRS)


def slim_wheel(path: str) -> dict:
    """Remove test-data members from one wheel in place; returns {wheel, removed, bytes_before, bytes_after}."""
    before = os.path.getsize(path)
    try:
        with zipfile.ZipFile(path) as zin:
            infos = zin.infolist()
            drop = [i.filename for i in infos if _is_test_member(i.filename)]
            if not drop:
                return {"wheel": os.path.basename(path), "removed": 0, "bytes_before": before,
                        "bytes_after": before}
            fd, tmp = tempfile.mkstemp(suffix=".whl", dir=os.path.dirname(os.path.abspath(path)))
            os.close(fd)
            try:
                with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zout:
                    for info in infos:
                        if _is_test_member(info.filename):
                            continue
                        data = zin.read(info.filename)
                        if info.filename.endswith(".dist-info/RECORD"):
                            lines = data.decode("utf-8").splitlines()
                            data = ("\n".join(l for l in lines if not _is_test_member(l.split(",", 1)[0]))
                                    + "\n").encode("utf-8")
                        zout.writestr(info, data)
                os.replace(tmp, path)
            except BaseException:
                os.unlink(tmp)
                raise
    except zipfile.BadZipFile as e:
        raise SystemExit(f"slim_wheels: {path} is not a wheel (zip) file: {e}") from None
    return {"wheel": os.path.basename(path), "removed": len(drop), "bytes_before": before,
            "bytes_after": os.path.getsize(path)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", help="folder of .whl files (e.g. .whl-gpu)")
    args = ap.parse_args(argv)
    if not os.path.isdir(args.folder):
        ap.error(f"folder {args.folder!r} does not exist")
    wheels = sorted(f for f in os.listdir(args.folder) if f.endswith(".whl"))
    if not wheels:
        ap.error(f"folder {args.folder!r} holds no .whl files")
    for name in wheels:
        print(json.dumps(slim_wheel(os.path.join(args.folder, name))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
