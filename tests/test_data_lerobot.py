"""LeRobot writer / reader (v2.1 layout here, v3.0 in test_data_lerobot_v3.py): bit-exact round trip in both
formats, video fidelity, crash-safe resume."""
import inspect
import json
import os
import re

import numpy as np
import pytest

from dem_jax.data import DatasetError, DatasetWriter, LeRobotDataset, kitchen_features, open_dataset
from dem_jax.data.synthetic import synthetic_episode
from dem_jax.data.video import VideoEncoder, decode_video, encode_video

CAMS = ["observation.images.robot0_agentview_left", "observation.images.robot0_eye_in_hand"]


def psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 10 * np.log10(255.0 ** 2 / mse)


@pytest.mark.parametrize("fmt", ["v3.0", "v2.1"])
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_round_trip_bit_identical(tmp_path, dtype, fmt):
    rng = np.random.default_rng(0)
    w = DatasetWriter(tmp_path / "ds", kitchen_features(32, dtype=dtype, pix_fmt="yuv444p"), dataset_format=fmt)
    eps = [synthetic_episode(rng, t, 32, dtype=np.dtype(dtype)) for t in (9, 14)]
    eps[0]["observation.state"][3, 5] = np.finfo(dtype).tiny  # subnormal-adjacent values survive
    for i, ep in enumerate(eps):
        assert w.add_episode(ep, f"task {i}", {"task_name": "T"}) == i
    w.finalize()
    ds = open_dataset(tmp_path / "ds")
    assert ds.v3 == (fmt == "v3.0") and ds.info["codebase_version"] == fmt
    assert ds.num_episodes == 2 and ds.num_frames == 23
    for i, ep in enumerate(eps):
        low = ds.read_lowdim(i, ("frame_index", "timestamp", "index"))
        for key in ("observation.state", "action"):
            assert low[key].dtype == np.dtype(dtype)
            assert low[key].tobytes() == ep[key].tobytes()
        assert np.array_equal(low["frame_index"], np.arange(len(ep["action"])))
        assert np.allclose(low["timestamp"], np.arange(len(ep["action"])) / 20.0)
        assert low["index"][0] == (0 if i == 0 else 9)
        assert ds.tasks[int(low["task_index"][0])] == f"task {i}"
        for cam in CAMS:
            frames = ds.read_video(i, cam)
            assert frames.shape == ep[cam].shape and frames.dtype == np.uint8
            assert psnr(frames, ep[cam]) >= 35.0


def test_layout_files_and_info(tmp_path):
    rng = np.random.default_rng(1)
    w = DatasetWriter(tmp_path / "ds", kitchen_features(32), dataset_format="v2.1")
    w.add_episode(synthetic_episode(rng, 6, 32), "open the drawer", {"task_name": "OpenDrawer"})
    w.finalize()
    root = tmp_path / "ds"
    for rel in ["meta/info.json", "meta/episodes.jsonl", "meta/tasks.jsonl", "meta/stats.json",
                "meta/episodes_stats.jsonl", "meta/modality.json", "meta/embodiment.json",
                "data/chunk-000/episode_000000.parquet"] + \
            [f"videos/chunk-000/{c}/episode_000000.mp4" for c in CAMS]:
        assert (root / rel).is_file(), rel
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v2.1" and info["fps"] == 20.0
    assert info["total_episodes"] == 1 and info["total_frames"] == 6 and info["total_videos"] == 2
    assert info["features"]["observation.state"]["shape"] == [16]
    assert info["features"][CAMS[0]]["info"]["video.codec"] == "h264"
    ep = json.loads((root / "meta/episodes.jsonl").read_text())
    assert ep == {"episode_index": 0, "tasks": ["open the drawer"], "length": 6,
                  "task_name": "OpenDrawer"}
    ds = LeRobotDataset(root)
    name_idx = ds.read_lowdim(0, ("annotation.human.task_name",))["annotation.human.task_name"]
    assert ds.tasks[int(name_idx[0])] == "OpenDrawer"
    st = json.loads((root / "meta/episodes_stats.jsonl").read_text())["stats"]
    assert st["action"]["count"] == [6] and np.asarray(st[CAMS[0]]["mean"]).shape == (3, 1, 1)


def test_video_psnr_and_resize(tmp_path):
    rng = np.random.default_rng(2)
    from dem_jax.data.synthetic import synthetic_frames
    frames = synthetic_frames(rng, 20, 64)
    encode_video(tmp_path / "a.mp4", frames, pix_fmt="yuv444p")
    assert psnr(decode_video(tmp_path / "a.mp4"), frames) >= 35.0
    small = decode_video(tmp_path / "a.mp4", size=32)
    assert small.shape == (20, 32, 32, 3)
    with pytest.raises(ValueError, match="even"):
        encode_video(tmp_path / "b.mp4", frames[:, :63, :63])


def test_resume_after_crash_never_corrupts_or_duplicates(tmp_path):
    rng = np.random.default_rng(3)
    root = tmp_path / "ds"
    w = DatasetWriter(root, kitchen_features(32), dataset_format="v2.1")
    for _ in range(2):
        w.add_episode(synthetic_episode(rng, 5, 32), "t")
    # Simulate a crash in the middle of committing episode 2: its files are in place, its stats
    # line written, its episodes.jsonl line torn; a recorder's temp files are left behind.
    w.add_episode(synthetic_episode(rng, 5, 32), "t")
    text = (root / "meta/episodes.jsonl").read_text().splitlines()
    (root / "meta/episodes.jsonl").write_text("\n".join(text[:2]) + "\n" + text[2][:17])
    rec = w.recorder()
    rec.add({**{c: np.zeros((32, 32, 3), np.uint8) for c in CAMS},
             "observation.state": np.zeros(16), "action": np.zeros(12)})
    w2 = DatasetWriter(root, kitchen_features(32))   # resumes in the dataset's format
    assert w2.num_episodes == 2 and w2.format == "v2.1"
    assert not (root / "data/chunk-000/episode_000002.parquet").exists()
    assert not (root / ".tmp").exists() or not any((root / ".tmp").iterdir())
    assert len((root / "meta/episodes_stats.jsonl").read_text().splitlines()) == 2
    assert w2.add_episode(synthetic_episode(rng, 7, 32), "t") == 2
    ds = LeRobotDataset(root)
    ds.validate(videos=True)
    assert [r["episode_index"] for r in ds.episodes] == [0, 1, 2]
    assert ds.read_lowdim(2, ("index",))["index"][0] == 10


def test_resume_with_other_features_is_refused(tmp_path):
    rng = np.random.default_rng(4)
    w = DatasetWriter(tmp_path / "ds", kitchen_features(32))
    w.add_episode(synthetic_episode(rng, 4, 32), "t")
    with pytest.raises(DatasetError, match="different features"):
        DatasetWriter(tmp_path / "ds", kitchen_features(64))


def test_writer_rejects_bad_steps(tmp_path):
    rng = np.random.default_rng(5)
    w = DatasetWriter(tmp_path / "ds", kitchen_features(32))
    ep = synthetic_episode(rng, 4, 32)
    ep["action"][2, 1] = np.nan
    with pytest.raises(ValueError, match="'action' has NaN"):
        w.add_episode(ep, "t")
    ep = synthetic_episode(rng, 4, 32)
    ep["observation.state"] = ep["observation.state"][:, :15]
    with pytest.raises(ValueError, match="'observation.state' has 15 values"):
        w.add_episode(ep, "t")
    assert w.num_episodes == 0


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="counts threads in /proc (Linux)")
def test_encoders_start_no_threads_of_their_own(tmp_path):
    """A collection keeps an encoder per world and camera open (256 for 128 worlds): each runs on the thread
    that feeds it, where libx264's own choice (threads=0) starts ~1.5 x the cores' threads per encoder."""
    def threads():
        return int(re.search(r"Threads:\s+(\d+)", open("/proc/self/status").read()).group(1))

    frame = np.zeros((256, 256, 3), np.uint8)   # libx264 caps its threads by the frame's height
    added = {}
    for n_threads in (1, 0, 1):   # the first round starts whatever else a first encoder starts
        before = threads()
        encs = [VideoEncoder(tmp_path / f"{n_threads}_{i}_{before}.mp4", 256, 256, threads=n_threads)
                for i in range(4)]
        for e in encs:
            e.write(frame)
            e.write(frame)
        added[n_threads] = threads() - before
        for e in encs:
            e.close()
    assert added[1] <= 0, added
    assert added[0] >= 4 or (os.cpu_count() or 1) == 1, added   # the check itself can tell
    assert inspect.signature(VideoEncoder).parameters["threads"].default == 1
