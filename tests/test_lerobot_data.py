"""Demonstrations as LeRobotDataset v3 (issue #32): zarr -> LeRobot -> zarr identical, features mapped by name."""

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr

from radp_bench.cli import main
from radp_bench.data import collect_demos, convert_dataset, load_demos
from radp_bench.lerobot_data import feature_names, read_lerobot, write_lerobot

FRANKA_PARTS = {"q": slice(0, 7), "command": slice(7, 14), "ee": slice(14, 17), "goal": slice(17, 20)}


@pytest.fixture(scope="module")
def reach_zarr(tmp_path_factory):
    return collect_demos(tmp_path_factory.mktemp("d") / "reach.zarr", n_episodes=4, episode_len=12, seed=3,
                         progress=False)


def test_zarr_to_lerobot_to_zarr_is_identical(reach_zarr, tmp_path):
    lr = convert_dataset(reach_zarr, tmp_path / "lr", "lerobot")
    back = convert_dataset(lr, tmp_path / "back.zarr", "zarr")
    for a, b in zip(load_demos(reach_zarr), load_demos(back), strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    assert dict(zarr.open_group(str(back)).attrs) == dict(zarr.open_group(str(reach_zarr)).attrs)
    # the LeRobot layout: v3.0 info, one data file of fixed-size float32 lists, episode rows, tasks, stats
    info = json.loads((lr / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 4 and info["total_frames"] == 48
    assert info["fps"] == 80 and info["features"]["observation.state"]["names"] == ["ee.x", "ee.y", "ee.z"]
    assert info["features"]["observation.environment_state"]["names"] == ["goal.x", "goal.y", "goal.z"]
    data = pq.read_table(lr / "data" / "chunk-000" / "file-000.parquet")
    assert str(data.schema.field("action").type) == "fixed_size_list<element: float>[3]"
    assert data.column("frame_index").to_pylist()[:13] == [*range(12), 0]
    eps = pq.read_table(lr / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pydict()
    assert eps["dataset_to_index"] == [12, 24, 36, 48] and eps["tasks"] == [["reach-v3"]] * 4
    obs, act, _ = load_demos(reach_zarr)
    stats = json.loads((lr / "meta" / "stats.json").read_text())
    np.testing.assert_allclose(stats["action"]["max"], act.max(0))
    np.testing.assert_allclose(stats["observation.environment_state"]["mean"], obs[:, 3:].mean(0), rtol=1e-6)


def test_collect_writes_lerobot_directly(reach_zarr, tmp_path):
    lr = collect_demos(tmp_path / "lr", n_episodes=4, episode_len=12, seed=3, progress=False, format="lerobot")
    for a, b in zip(load_demos(reach_zarr), load_demos(lr), strict=True):
        assert np.array_equal(a, b)


def test_features_are_mapped_by_name_not_position(tmp_path):
    rng = np.random.default_rng(0)
    obs, act = rng.standard_normal((30, 20)).astype(np.float32), rng.standard_normal((30, 7)).astype(np.float32)
    ends = np.array([10, 30])
    si, sn, ei, en = feature_names(FRANKA_PARTS, 20)
    assert sn[:2] == ["q.0", "q.1"] and sn[-3:] == ["ee.x", "ee.y", "ee.z"] and en == ["goal.x", "goal.y", "goal.z"]
    write_lerobot(tmp_path / "a", obs, act, ends, obs_parts=FRANKA_PARTS, fps=20, task="franka-reach", attrs={})
    got = read_lerobot(tmp_path / "a", FRANKA_PARTS, 20)
    assert np.array_equal(got[0], obs) and np.array_equal(got[1], act) and got[2].tolist() == [10, 30]
    # another tool wrote the same values with the state's elements in another order: the names put them back
    info_path = tmp_path / "a" / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    f = tmp_path / "a" / "data" / "chunk-000" / "file-000.parquet"
    t = pq.read_table(f)
    state = np.asarray(t.column("observation.state").to_pylist(), np.float32)[:, ::-1]
    import pyarrow as pa
    col = pa.FixedSizeListArray.from_arrays(pa.array(state.reshape(-1)), state.shape[1])
    pq.write_table(t.set_column(0, "observation.state", col), f)
    info["features"]["observation.state"]["names"] = info["features"]["observation.state"]["names"][::-1]
    info_path.write_text(json.dumps(info))
    assert np.array_equal(read_lerobot(tmp_path / "a", FRANKA_PARTS, 20)[0], obs)
    # frames stored out of order come back in episode order
    pq.write_table(pq.read_table(f).take(np.arange(29, -1, -1)), f)
    assert np.array_equal(read_lerobot(tmp_path / "a", FRANKA_PARTS, 20)[0], obs)


def test_a_dataset_that_does_not_fit_the_task_names_what_is_missing(reach_zarr, tmp_path):
    lr = convert_dataset(reach_zarr, tmp_path / "lr", "lerobot")
    with pytest.raises(ValueError, match=r"do not fit the task's observation \(20 values.*missing \['q.0'"):
        load_demos(lr, task="franka-reach")
    info_path = lr / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["features"]["observation.state"]["names"] = None
    info_path.write_text(json.dumps(info))
    with pytest.raises(ValueError, match="'observation.state' has no element names"):
        load_demos(lr)
    info["codebase_version"] = "v2.1"
    info_path.write_text(json.dumps(info))
    with pytest.raises(ValueError, match="LeRobotDataset 'v2.1'; radp reads 'v3.0'"):
        load_demos(lr)


def test_an_edited_lerobot_dataset_fails_its_checksum(reach_zarr, tmp_path):
    lr = convert_dataset(reach_zarr, tmp_path / "lr", "lerobot")
    f = lr / "data" / "chunk-000" / "file-000.parquet"
    t = pq.read_table(f)
    import pyarrow as pa
    a = np.asarray(t.column("action").to_pylist(), np.float32)
    a[5, 1] += 0.01
    pq.write_table(t.set_column(t.schema.get_field_index("action"), "action",
                                pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), 3)), f)
    with pytest.raises(ValueError, match="data/action does not match its recorded sha256"):
        load_demos(lr)
    shutil.rmtree(lr / "data")
    with pytest.raises(ValueError, match="has no data/chunk"):
        load_demos(lr)


def test_cli_exports_and_trains_from_a_lerobot_folder(reach_zarr, tmp_path, capsys):
    main(["export-dataset", "--data", str(reach_zarr), "--out", str(tmp_path / "lr")])
    assert "wrote 4 episodes, 48 frames" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        main(["export-dataset", "--data", str(reach_zarr), "--out", str(tmp_path / "lr")])
    assert e.value.code == 2 and "--overwrite" in capsys.readouterr().err
    main(["train", "--data", str(tmp_path / "lr"), "--out", str(tmp_path / "run"), "--steps", "2",
          "--batch-size", "4", "--checkpoint-every", "0"])
    from radp_core import Policy
    p = Policy.from_pretrained(tmp_path / "run" / "policy")
    assert p.config.obs_dim == 6 and p.config.task == "reach-v3"
    with pytest.raises(SystemExit) as e:
        main(["train", "--task", "franka-reach", "--data", str(tmp_path / "lr"), "--out", str(tmp_path / "run2"),
              "--steps", "2"])
    assert e.value.code == 1 and "do not fit the task's observation" in capsys.readouterr().err
