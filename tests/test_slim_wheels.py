"""benchmarks/slim_wheels.py: test data leaves the wheel and its RECORD, everything else stays byte for byte."""
import json
import zipfile

import pytest

from _scripts import load_benchmark


MEMBERS = {
    "pkg/__init__.py": b"x = 1\n",
    "pkg/_src/solver.py": b"def solve(): pass\n",
    "pkg/test_data/mesh.stl": b"\0" * 4096,
    "pkg/test_data/assets/body.obj": b"v 0 0 0\n" * 100,
    "pkg/sub/testdata/a.xml": b"<mujoco/>",
    "pkg/my_test_data_reader.py": b"# not a test-data folder\n",
}


def _write_wheel(path):
    record = "".join(f"{name},sha256=abc,{len(data)}\n" for name, data in MEMBERS.items())
    record += "pkg-1.0.dist-info/RECORD,,\n"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in MEMBERS.items():
            z.writestr(name, data)
        z.writestr("pkg-1.0.dist-info/RECORD", record)


def test_strips_test_data_members_and_their_record_lines(tmp_path, capsys):
    mod = load_benchmark("slim_wheels")
    wheel = tmp_path / "pkg-1.0-py3-none-any.whl"
    _write_wheel(wheel)
    plain = tmp_path / "other-1.0-py3-none-any.whl"
    with zipfile.ZipFile(plain, "w") as z:
        z.writestr("other/__init__.py", b"")
    plain_bytes = plain.read_bytes()

    assert mod.main([str(tmp_path)]) == 0
    rows = {r["wheel"]: r for r in map(json.loads, capsys.readouterr().out.splitlines())}
    assert rows[wheel.name]["removed"] == 3 and rows[plain.name]["removed"] == 0
    assert rows[wheel.name]["bytes_after"] < rows[wheel.name]["bytes_before"]
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        record = z.read("pkg-1.0.dist-info/RECORD").decode().splitlines()
        kept = {n: z.read(n) for n in names if not n.endswith("RECORD")}
    assert names == {"pkg/__init__.py", "pkg/_src/solver.py", "pkg/my_test_data_reader.py",
                     "pkg-1.0.dist-info/RECORD"}
    assert kept == {n: MEMBERS[n] for n in kept}
    assert [l.split(",")[0] for l in record] == ["pkg/__init__.py", "pkg/_src/solver.py",
                                                 "pkg/my_test_data_reader.py", "pkg-1.0.dist-info/RECORD"]
    assert plain.read_bytes() == plain_bytes  # nothing to strip: untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([wheel.name, plain.name])  # no temp left


def test_refuses_a_file_that_is_not_a_wheel_and_leaves_it(tmp_path):
    mod = load_benchmark("slim_wheels")
    bad = tmp_path / "broken-1.0-py3-none-any.whl"
    bad.write_bytes(b"not a zip")
    with pytest.raises(SystemExit, match="broken-1.0-py3-none-any.whl is not a wheel"):
        mod.main([str(tmp_path)])
    assert bad.read_bytes() == b"not a zip"
    with pytest.raises(SystemExit):
        mod.main([str(tmp_path / "missing")])
