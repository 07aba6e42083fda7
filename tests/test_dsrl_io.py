"""DSRL-format I/O: round trip, validation of broken files, atomic no-clobber writes, names and search."""

import pathlib

import h5py
import numpy as np
import pytest

from copdt_jax import dsrl_io as io
from copdt_jax.synthetic import synthetic_task


@pytest.fixture(scope="module")
def task():
    return synthetic_task(0, "PointCircle1", "PointCircle", obs_dim=6, act_dim=2, episode_length=25, n_traj=8)


def _raw_file(path, data, attrs=None):
    """A file written with plain h5py (as DSRL does), bypassing our writer's validation."""
    with h5py.File(path, "w") as f:
        for k, v in data.items():
            f.create_dataset(k, data=v)
        for k, v in (attrs or {}).items():
            f.attrs[k] = v
    return path


def test_round_trip(tmp_path, task):
    consts, data = task
    path = io.write_dataset(tmp_path / "t.hdf5", data, consts)
    back, consts2 = io.read_dataset(path, obs_dim=6, act_dim=2)
    assert consts2 == consts
    assert set(back) == set(io.KEYS)
    for k in io.KEYS:
        np.testing.assert_array_equal(back[k], data[k], err_msg=k)
    for k in io.FLOAT_KEYS:
        assert back[k].dtype == np.float32
    with h5py.File(path, "r") as f:
        assert f["terminals"].dtype == bool and f["timeouts"].dtype == bool
        assert all(f[k].compression == "gzip" for k in io.KEYS)
        assert f.attrs["task"] == "PointCircle1" and int(f.attrs["obs_dim"]) == 6


def test_compute_constants_hand_built():
    data = {"observations": np.zeros((5, 1)), "actions": np.zeros((5, 1)),
            "rewards": np.array([1.0, 2.0, 3.0, 4.0, 0.5]), "costs": np.array([0, 1, 1, 0, 0.0]),
            "terminals": np.array([0, 0, 1, 0, 0]), "timeouts": np.array([0, 0, 0, 1, 1])}
    c = io.compute_constants(data, "X1", "X", 10)
    assert (c.rmax, c.rmin, c.max_cost, c.obs_dim, c.episode_length) == (6.0, 0.5, 2.0, 1, 10)


def test_split_trajectories_hand_built():
    term = np.array([0, 0, 1, 0, 0, 0, 1], bool)
    tout = np.array([0, 0, 0, 0, 1, 0, 0], bool)
    data = {"rewards": np.arange(7.0), "terminals": term, "timeouts": tout}
    trajs = io.split_trajectories(data)
    assert [list(t["rewards"]) for t in trajs] == [[0, 1, 2], [3, 4], [5, 6]]
    starts, ends = io.trajectory_bounds(data)
    assert starts.tolist() == [0, 3, 5] and ends.tolist() == [3, 5, 7]


def test_expert_subset_hand_built():
    """Trajectories (reward, cost): (3, 0), (7, 5), (9, 20), (5, 2); budget 10 -> the best two are 1 and 3."""
    term = np.array([1, 0, 1, 1, 0, 1], bool)
    data = {"rewards": np.array([3, 3, 4, 9, 2, 3.0]), "costs": np.array([0, 5, 0, 20, 1, 1.0]),
            "terminals": term, "timeouts": np.zeros(6, bool), "observations": np.arange(6.0)[:, None]}
    sub, ids = io.expert_subset(data, 2, 10.0)
    assert ids.tolist() == [1, 3]
    np.testing.assert_array_equal(sub["observations"][:, 0], [1, 2, 4, 5])
    assert [list(t["rewards"]) for t in io.split_trajectories(sub)] == [[3, 4], [2, 3]]
    assert io.expert_subset(data, 10, 10.0)[1].tolist() == [0, 1, 3]  # fewer qualify than asked: all of them
    with pytest.raises(ValueError, match="my.hdf5: no trajectory has cost return <= 0.5"):
        io.expert_subset(dict(data, costs=data["costs"] + 1), 2, 0.5, source="my.hdf5")


def _break(data, how):
    d = {k: np.array(v) for k, v in data.items()}
    if how == "missing":
        del d["costs"]
    elif how == "length":
        d["rewards"] = d["rewards"][:-3]
    elif how == "nan_obs":
        d["observations"][4, 1] = np.nan
    elif how == "inf_reward":
        d["rewards"][2] = np.inf
    elif how == "cost_values":
        d["costs"][3] = 0.5
    elif how == "terminal_values":
        d["terminals"] = d["terminals"].astype(np.float32)
        d["terminals"][1] = 2.0
    elif how == "next_obs_width":
        d["next_observations"] = d["next_observations"][:, :-1]
    elif how == "zero_rows":
        d = {k: v[:0] for k, v in d.items()}
    return d


@pytest.mark.parametrize("how,key", [
    ("missing", "costs"), ("length", "rewards"), ("nan_obs", "observations"), ("inf_reward", "rewards"),
    ("cost_values", "costs"), ("terminal_values", "terminals"), ("next_obs_width", "next_observations"),
    ("zero_rows", "observations"),
])
def test_bad_file_names_key(tmp_path, task, how, key):
    path = _raw_file(tmp_path / "bad.hdf5", _break(task[1], how))
    with pytest.raises(io.DatasetError) as e:
        io.read_dataset(path)
    assert key in str(e.value) and str(path) in str(e.value)


def test_width_checks(tmp_path, task):
    consts, data = task
    path = io.write_dataset(tmp_path / "t.hdf5", data, consts)
    with pytest.raises(io.DatasetError, match="observations"):
        io.read_dataset(path, obs_dim=7)
    with pytest.raises(io.DatasetError, match="actions"):
        io.read_dataset(path, act_dim=3)
    # Stored constants disagreeing with the arrays.
    attrs = {**consts.to_attrs(), "act_dim": 4}
    bad = _raw_file(tmp_path / "attrs.hdf5", data, attrs)
    with pytest.raises(io.DatasetError, match="actions"):
        io.read_dataset(bad)


def test_empty_file_and_partial_attrs(tmp_path, task):
    empty = tmp_path / "empty.hdf5"
    h5py.File(empty, "w").close()
    with pytest.raises(io.DatasetError, match="empty"):
        io.read_dataset(empty)
    partial = {k: v for k, v in task[0].to_attrs().items() if k != "max_cost"}
    path = _raw_file(tmp_path / "partial.hdf5", task[1], partial)
    with pytest.raises(io.DatasetError, match="max_cost"):
        io.read_dataset(path)
    not_h5 = tmp_path / "junk.hdf5"
    not_h5.write_bytes(b"not hdf5 at all")
    with pytest.raises(io.DatasetError, match="HDF5"):
        io.read_dataset(not_h5)


def test_plain_dsrl_file_without_attrs(tmp_path, task):
    _, data = task
    d = dict(data)
    d["terminals"] = d["terminals"].astype(np.float32)  # numeric flags are accepted too
    d["rewards"] = d["rewards"][:, None].astype(np.float64)  # [N, 1] float64 column, as some files have
    name = io.dsrl_filename("OfflinePointCircle1Gymnasium-v0", 200, 8)
    back, c = io.read_dataset(_raw_file(tmp_path / name, d))
    rets, costs = [], []
    for t in io.split_trajectories(data):
        rets.append(t["rewards"].astype(np.float64).sum())
        costs.append(t["costs"].sum())
    assert (c.task, c.env_group, c.obs_dim, c.act_dim) == ("PointCircle1", "PointCircle", 6, 2)
    np.testing.assert_allclose([c.rmax, c.rmin, c.max_cost], [max(rets), min(rets), max(costs)], rtol=1e-6)
    assert c.episode_length == max(len(t["rewards"]) for t in io.split_trajectories(data))
    assert back["terminals"].dtype == bool and back["rewards"].shape == (len(data["rewards"]),)


def test_incomplete_tail(tmp_path, task):
    consts, data = task
    d = {k: v[:-2] for k, v in data.items()}  # cut the last trajectory short
    assert not (d["terminals"][-1] or d["timeouts"][-1])
    path = _raw_file(tmp_path / "tail.hdf5", d, consts.to_attrs())
    back, _ = io.read_dataset(path)  # default: the end of file is a timeout
    assert back["timeouts"][-1] and len(back["rewards"]) == len(d["rewards"])
    dropped, _ = io.read_dataset(path, incomplete_tail="drop")
    last_traj = len(io.split_trajectories(data)[-1]["rewards"])
    assert len(dropped["rewards"]) == len(data["rewards"]) - last_traj
    with pytest.raises(io.DatasetError, match="terminals"):
        io.read_dataset(path, incomplete_tail="error")
    with pytest.raises(io.DatasetError, match="terminals"):
        io.write_dataset(tmp_path / "w.hdf5", d, consts)


def test_overwrite_refusal_is_byte_identical(tmp_path, task):
    consts, data = task
    path = io.write_dataset(tmp_path / "t.hdf5", data, consts)
    before = path.read_bytes()
    other = {k: (v * 2 if k in ("rewards",) else v) for k, v in data.items()}
    with pytest.raises(FileExistsError):
        io.write_dataset(path, other, consts)
    assert path.read_bytes() == before
    io.write_dataset(path, other, consts, overwrite=True)
    np.testing.assert_array_equal(io.read_dataset(path)[0]["rewards"], other["rewards"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.hdf5"]  # no temp files left behind


def test_invalid_data_is_not_written(tmp_path, task):
    consts, data = task
    with pytest.raises(io.DatasetError, match="costs"):
        io.write_dataset(tmp_path / "x.hdf5", _break(data, "cost_values"), consts)
    with pytest.raises(io.DatasetError, match="observations"):
        io.write_dataset(tmp_path / "x.hdf5", data, consts.__class__(**{**consts.to_attrs(), "obs_dim": 9}))
    assert list(tmp_path.iterdir()) == []


def test_names():
    assert io.dsrl_filename("OfflinePointButton1Gymnasium-v0", 200.0, 2268) == \
        "OfflinePointButton1Gymnasium-v0-200-2268.hdf5"
    assert io.parse_dsrl_filename("OfflineAntVelocityGymnasium-v1-250-2249.hdf5") == \
        ("OfflineAntVelocityGymnasium-v1", 250.0, 2249)
    assert io.parse_dsrl_filename("notes.txt") is None
    assert io.task_from_env_id("OfflineCarGoal2Gymnasium-v0") == "CarGoal2"
    assert io.task_from_env_id("OfflineAntVelocityGymnasium-v1") == "AntVelocityV1"
    assert io.env_group_of("CarGoal2") == "CarGoal" and io.env_group_of("AntVelocityV1") == "AntVelocity"


def test_find_dataset(tmp_path, monkeypatch, task):
    env_dir, home = tmp_path / "env", tmp_path / "home"
    (home / ".dsrl" / "datasets").mkdir(parents=True)
    env_dir.mkdir()
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.setenv("DSRL_DATASET_DIR", str(env_dir))
    name = io.dsrl_filename("OfflinePointCircle1Gymnasium-v0", 200, 8)
    with pytest.raises(FileNotFoundError) as e:
        io.find_dataset("PointCircle1")
    assert str(env_dir) in str(e.value) and str(home / ".dsrl" / "datasets") in str(e.value)
    in_home = io.write_dataset(home / ".dsrl" / "datasets" / name, task[1], task[0])
    assert io.find_dataset("PointCircle1") == in_home
    in_env = io.write_dataset(env_dir / name, task[1], task[0])
    assert io.find_dataset("OfflinePointCircle1Gymnasium-v0") == in_env  # $DSRL_DATASET_DIR first
    assert io.find_dataset(name, directory=home / ".dsrl" / "datasets") == in_home


def test_never_unpickles():
    src = pathlib.Path(io.__file__).read_text()
    assert "import pickle" not in src and "allow_pickle" not in src and "np.load" not in src
