"""Bad data: every case raises DatasetError naming the file and the field."""
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dem_jax.data import DatasetError, LeRobotDataset, open_dataset
from dem_jax.data.loader import DataLoader
from dem_jax.data.synthetic import make_synthetic_dataset

PARQUET = "data/chunk-000/episode_000001.parquet"
VIDEO = "videos/chunk-000/observation.images.robot0_eye_in_hand/episode_000001.mp4"


@pytest.fixture()
def root(tmp_path):
    make_synthetic_dataset(tmp_path / "ds", num_episodes=3, length=(6, 8), size=16, finalize=False,
                           dataset_format="v2.1")   # the v2.1 per-episode files; v3.0: test_data_lerobot_v3.py
    return tmp_path / "ds"


def _rewrite_column(root, name, fn):
    path = root / PARQUET
    table = pq.read_table(path)
    i = table.column_names.index(name)
    table = table.set_column(i, name, fn(table.column(name)))
    pq.write_table(table, path)
    return path


def _vec(values, dtype):
    arr = np.asarray(values, dtype)
    return pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1)), arr.shape[1])


def test_missing_info_json(root):
    (root / "meta/info.json").unlink()
    with pytest.raises(DatasetError, match=r"meta/info.json: file is missing"):
        LeRobotDataset(root)


def test_missing_dataset_dir(tmp_path):
    with pytest.raises(DatasetError, match="dataset directory is missing"):
        open_dataset(tmp_path / "nope")


def test_missing_parquet(root):
    (root / PARQUET).unlink()
    ds = LeRobotDataset(root)
    with pytest.raises(DatasetError, match=r"episode_000001.parquet: episode parquet file is missing"):
        ds.check_files()
    with pytest.raises(DatasetError, match=r"episode_000001.parquet: episode parquet file is missing"):
        DataLoader(root, batch_size=2)


def test_missing_video(root):
    (root / VIDEO).unlink()
    with pytest.raises(DatasetError, match=r"episode_000001.mp4: field "
                       r"'observation.images.robot0_eye_in_hand': episode video file is missing"):
        DataLoader(root, batch_size=2)


def test_missing_column(root):
    path = root / PARQUET
    pq.write_table(pq.read_table(path).drop_columns(["action"]), path)
    with pytest.raises(DatasetError, match=r"episode_000001.parquet: field 'action': column missing"):
        LeRobotDataset(root).read_lowdim(1)


@pytest.mark.parametrize("bad,kind", [(np.nan, "NaN"), (np.inf, "inf"), (-np.inf, "inf")])
@pytest.mark.parametrize("field", ["observation.state", "action"])
def test_nonfinite_values(root, field, bad, kind):
    def poison(col):
        arr = np.stack(col.to_pylist()).astype(np.float32)
        arr[2, 1] = bad
        return _vec(arr, np.float32)
    _rewrite_column(root, field, poison)
    with pytest.raises(DatasetError, match=rf"episode_000001.parquet: field '{field}': {kind} at "
                       r"row 2, dim 1"):
        LeRobotDataset(root).read_lowdim(1)


def test_shape_disagrees_with_info(root):
    _rewrite_column(root, "observation.state",
                    lambda col: _vec(np.stack(col.to_pylist())[:, :15], np.float32))
    with pytest.raises(DatasetError, match=r"field 'observation.state': shape \[15\] disagrees with "
                       r"info.json shape \[16\]"):
        LeRobotDataset(root).read_lowdim(1)


def test_dtype_disagrees_with_info(root):
    _rewrite_column(root, "action", lambda col: _vec(np.stack(col.to_pylist()), np.float64))
    with pytest.raises(DatasetError, match=r"field 'action': dtype float64 disagrees with info.json "
                       r"dtype float32"):
        LeRobotDataset(root).read_lowdim(1)


def test_row_count_disagrees_with_episodes_jsonl(root):
    path = root / PARQUET
    pq.write_table(pq.read_table(path).slice(0, 3), path)
    with pytest.raises(DatasetError, match=r"episode_000001.parquet: field 'observation.state': 3 rows "
                       r"but episodes.jsonl length is"):
        LeRobotDataset(root).read_lowdim(1)


def test_video_frame_count_disagrees(root):
    from dem_jax.data.video import encode_video
    encode_video(root / VIDEO, np.zeros((2, 16, 16, 3), np.uint8))
    with pytest.raises(DatasetError, match=r"episode_000001.mp4: field "
                       r"'observation.images.robot0_eye_in_hand': 2 video frames but"):
        LeRobotDataset(root).read_video(1, "observation.images.robot0_eye_in_hand")


def test_video_shape_disagrees_with_info(root):
    from dem_jax.data.video import encode_video
    n = LeRobotDataset(root).episodes[1]["length"]
    encode_video(root / VIDEO, np.zeros((n, 32, 32, 3), np.uint8))
    with pytest.raises(DatasetError, match=r"frame shape \[32, 32, 3\] disagrees with info.json"):
        LeRobotDataset(root).read_video(1, "observation.images.robot0_eye_in_hand")


def test_unknown_task_index(root):
    _rewrite_column(root, "task_index", lambda col: pa.array(np.full(len(col), 99, np.int64)))
    with pytest.raises(DatasetError, match=r"episode_000001.parquet: field 'task_index': unknown task "
                       r"index 99"):
        LeRobotDataset(root).read_lowdim(1)


def test_empty_dataset(root):
    (root / "meta/episodes.jsonl").write_text("")
    with pytest.raises(DatasetError, match=r"meta/episodes.jsonl: empty dataset: no episodes"):
        LeRobotDataset(root)
    with pytest.raises(DatasetError, match="empty dataset"):
        DataLoader([], batch_size=2)


def test_episodes_jsonl_missing_key(root):
    (root / "meta/episodes.jsonl").write_text(json.dumps({"episode_index": 0}) + "\n")
    with pytest.raises(DatasetError, match=r"episodes.jsonl: field 'length': line 1: key missing"):
        LeRobotDataset(root)


def test_info_missing_feature(root):
    info = json.loads((root / "meta/info.json").read_text())
    del info["features"]["action"]
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"meta/info.json: field 'action': feature missing"):
        LeRobotDataset(root)


def test_unknown_camera(root):
    with pytest.raises(DatasetError, match=r"modality.json: field 'video.robot0_top': unknown camera"):
        DataLoader(root, batch_size=2, cameras=["robot0_top"])


def test_modality_slice_wrong_size(root):
    mod = json.loads((root / "meta/modality.json").read_text())
    mod["state"]["gripper_qpos"]["end"] = 15
    (root / "meta/modality.json").write_text(json.dumps(mod))
    with pytest.raises(DatasetError, match=r"modality.json: field 'state.gripper_qpos': slice 14:15 "
                       r"has 1 dims, expected 2"):
        open_dataset(root)


def test_missing_stats(root):
    with DataLoader(root, batch_size=2) as loader:
        with pytest.raises(DatasetError, match=r"stats.json: field 'observation.state': statistics "
                           r"missing"):
            loader.stats()


def test_loader_surfaces_bad_episode_content(root):
    def poison(col):
        arr = np.stack(col.to_pylist()).astype(np.float32)
        arr[0, 0] = np.nan
        return _vec(arr, np.float32)
    _rewrite_column(root, "action", poison)
    with DataLoader(root, batch_size=2, shard_episodes=1) as dl:
        with pytest.raises(DatasetError, match=r"episode_000001.parquet: field 'action': NaN at row 0"):
            for _ in range(3 * dl.batches_per_epoch):
                next(dl)
