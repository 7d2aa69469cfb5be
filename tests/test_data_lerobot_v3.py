"""LeRobot v3.0 (the default format): layout, videos back to back, crash-safe resume, file limits, yuv420p, and
reading a dataset lerobot 0.4.4 wrote (tests/fixtures, no lerobot needed)."""
import json
import shutil
from pathlib import Path

import av
import numpy as np
import pyarrow.parquet as pq
import pytest

from dem_jax.data import DatasetError, DatasetWriter, LeRobotDataset, kitchen_features, open_dataset
from dem_jax.data import lerobot_v3 as v3
from dem_jax.data import video
from dem_jax.data.lerobot import readable_episodes
from dem_jax.data.loader import DataLoader
from dem_jax.data.synthetic import synthetic_episode
from dem_jax.data.writer_v3 import V3Store

CAMS = ["observation.images.robot0_agentview_left", "observation.images.robot0_eye_in_hand"]
FIXTURE = Path(__file__).parent / "fixtures" / "lerobot_0.4.4_av1"


def psnr(a, b):
    return 10 * np.log10(255.0 ** 2 / np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))


def same_frames(got, want, db=40.0) -> bool:
    """``got`` are ``want``'s frames up to libx264's run-to-run jitter: the same count, each frame equal or within
    ``db`` of its counterpart. libx264 is not bit-reproducible from run to run inside one test process (~1 run in
    5 here): two encodes of the same frames came 43-45 dB apart, where the next frame of an episode is ~36 dB
    away and another episode's ~18 dB."""
    return got.shape == want.shape and all(np.array_equal(g, w) or psnr(g, w) >= db for g, w in zip(got, want))


def _write(root, lengths, seed=0, **kw):
    rng = np.random.default_rng(seed)
    w = DatasetWriter(root, kitchen_features(32), **kw)
    eps = [synthetic_episode(rng, t, 32) for t in lengths]
    for i, ep in enumerate(eps):
        w.add_episode(ep, f"task {i % 2}", {"task_name": "OpenDrawer", "batch": i})
    return w, eps


def _check_consistent(root, eps, presets=None):
    """The dataset reads back as ``eps`` (states bit-exact; each episode's frames those of its own mp4 encoded with
    ``presets[i]``, up to libx264's run-to-run jitter; that packets are copied, not re-encoded, is
    test_a_video_file_is_its_episodes_back_to_back's) and holds lerobot's invariants."""
    ds = LeRobotDataset(root)
    ds.validate(videos=True)
    assert ds.v3 and ds.num_episodes == len(eps)
    rows = ds.episodes
    assert [r["episode_index"] for r in rows] == list(range(len(eps)))
    assert [r["dataset_from_index"] for r in rows] == [0] + [r["dataset_to_index"] for r in rows[:-1]]
    index = np.concatenate([pq.read_table(p, columns=["index"]).column("index").to_numpy()
                            for p in sorted((root / "data").glob("chunk-*/file-*.parquet"))])
    assert index.tolist() == list(range(sum(len(e["action"]) for e in eps)))   # rows in order, files in order
    for i, ep in enumerate(eps):
        assert ds.read_lowdim(i)["observation.state"].tobytes() == ep["observation.state"].tobytes()
        solo = root.parent / f"solo_{i}.mp4"
        video.encode_video(solo, ep[CAMS[1]], preset=(presets or {}).get(i, "veryfast"))
        assert same_frames(ds.read_video(i, CAMS[1]), video.decode_video(solo)), i
    info = json.loads((root / "meta/info.json").read_text())
    assert info["total_episodes"] == len(eps) and info["total_frames"] == len(index)
    assert not list(root.rglob("*.partial")) and not (root / ".staging").exists()


def test_layout_files_info_and_episode_rows(tmp_path):
    root = tmp_path / "ds"
    w, eps = _write(root, (6, 9))
    w.finalize()
    files = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    assert files == ["data/chunk-000/file-000.parquet", "meta/embodiment.json",
                     "meta/episodes/chunk-000/file-000.parquet", "meta/info.json", "meta/modality.json",
                     "meta/stats.json", "meta/tasks.parquet"] + [f"videos/{c}/chunk-000/file-000.mp4" for c in CAMS]
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20 and info["total_tasks"] == 3
    assert info["data_path"] == v3.DATA_PATH and info["video_path"] == v3.VIDEO_PATH
    assert (info["chunks_size"], info["data_files_size_in_mb"], info["video_files_size_in_mb"]) == (1000, 100, 200)
    tasks = pq.read_table(root / "meta/tasks.parquet")   # lerobot reads it with pandas: the text is the index
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]
    assert tasks.to_pylist() == [{"task_index": 0, "__index_level_0__": "task 0"},
                                 {"task_index": 1, "__index_level_0__": "OpenDrawer"},
                                 {"task_index": 2, "__index_level_0__": "task 1"}]
    rows = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [(r["episode_index"], r["tasks"], r["length"], r["task_name"], r["batch"]) for r in rows] == \
        [(0, ["task 0"], 6, "OpenDrawer", 0), (1, ["task 1"], 9, "OpenDrawer", 1)]
    assert [(r["dataset_from_index"], r["dataset_to_index"], r["data/file_index"]) for r in rows] == \
        [(0, 6, 0), (6, 15, 0)]
    for c in CAMS:
        assert [(r[f"videos/{c}/from_timestamp"], r[f"videos/{c}/to_timestamp"]) for r in rows] == \
            [(0.0, 0.3), (0.3, 0.75)]
    assert rows[1]["stats/action/count"] == [9] and np.asarray(rows[0][f"stats/{CAMS[0]}/mean"]).shape == (3, 1, 1)
    assert pq.read_metadata(root / "data/chunk-000/file-000.parquet").num_row_groups == 2   # one per episode
    stats = json.loads((root / "meta/stats.json").read_text())
    assert {"q01", "q99", "constant"} <= set(stats["action"]) and np.asarray(stats[CAMS[0]]["std"]).shape == (3, 1, 1)
    assert w.episodes == [{"episode_index": 0, "tasks": ["task 0"], "length": 6, "task_name": "OpenDrawer", "batch": 0},
                          {"episode_index": 1, "tasks": ["task 1"], "length": 9, "task_name": "OpenDrawer", "batch": 1}]
    _check_consistent(root, eps)


def test_a_video_file_is_its_episodes_back_to_back(tmp_path):
    """The episodes' packets are copied, not re-encoded: the joined file decodes to the episodes' own decodes,
    each frame at from_timestamp + i / fps."""
    rng = np.random.default_rng(1)
    clips = [synthetic_episode(rng, t, 32)[CAMS[0]] for t in (5, 7, 3)]
    for i, c in enumerate(clips):
        video.encode_video(tmp_path / f"{i}.mp4", c)
    spans = video.concat_videos([tmp_path / f"{i}.mp4" for i in range(3)], tmp_path / "all.mp4")
    assert spans == [(0.0, 0.25), (0.25, 0.6), (0.6, 0.75)]
    whole = video.decode_video(tmp_path / "all.mp4")
    assert np.array_equal(whole, np.concatenate([video.decode_video(tmp_path / f"{i}.mp4") for i in range(3)]))
    with av.open(str(tmp_path / "all.mp4")) as c:
        s = c.streams.video[0]
        assert [round(float(f.pts * s.time_base), 6) for f in c.decode(s)] == [round(i / 20, 6) for i in range(15)]
    assert np.array_equal(video.decode_video(tmp_path / "all.mp4", span=(0.25, 0.6, 20.0)), whole[5:12])
    video.encode_video(tmp_path / "fast.mp4", clips[0], preset="ultrafast")   # other SPS / PPS
    with pytest.raises(ValueError, match="encoded differently"):
        video.concat_videos([tmp_path / "0.mp4", tmp_path / "fast.mp4"], tmp_path / "bad.mp4")


def _crash_in(monkeypatch, target, name):
    def boom(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(target, name, boom)


@pytest.mark.parametrize("crash", ["before_commit_point", "in_flush_before_episodes", "in_flush_after_episodes"])
def test_resume_after_a_crash_never_corrupts_or_duplicates(tmp_path, monkeypatch, crash):
    root = tmp_path / "ds"
    w, eps = _write(root, (5, 6))
    w.flush()                                    # episodes 0, 1 in file-000
    rng = np.random.default_rng(7)
    eps += [synthetic_episode(rng, 4, 32)]
    w.add_episode(eps[2], "task 2")              # episode 2: staged
    assert readable_episodes(root) == 2 and LeRobotDataset(root).num_episodes == 2
    if crash == "before_commit_point":           # episode 3's files staged, its journal line torn; a recorder's
        shutil.copytree(root / ".staging/episode_000002", root / ".staging/episode_000003")   # temp files left
        with open(root / ".staging/episodes.jsonl", "a") as f:
            f.write('{"episode": {"episode_index": 3, "len')
        w.recorder().add({**{c: np.zeros((32, 32, 3), np.uint8) for c in CAMS},
                          "observation.state": np.zeros(16), "action": np.zeros(12)})
    else:   # the flush writes data/ and videos/ file-001, then dies before / after rewriting meta/episodes
        target = (v3, "write_episodes") if crash == "in_flush_before_episodes" else (V3Store, "_write_journal")
        _crash_in(monkeypatch, *target)
        with pytest.raises(KeyboardInterrupt):
            w.flush()
        monkeypatch.undo()
        assert (root / "data/chunk-000/file-001.parquet").is_file()
    w2 = DatasetWriter(root, kitchen_features(32))
    flushed = 3 if crash == "in_flush_after_episodes" else 2
    assert w2.num_episodes == 3 and readable_episodes(root) == flushed
    assert len(list((root / ".staging").glob("episode_*"))) == 3 - flushed
    assert not (root / ".tmp").exists() and not list(root.rglob("*.partial"))
    if crash == "in_flush_before_episodes":      # its unreferenced files are gone
        assert not (root / "data/chunk-000/file-001.parquet").exists()
    eps += [synthetic_episode(rng, 7, 32)]
    assert w2.add_episode(eps[3], "task 3") == 3
    w2.finalize()
    _check_consistent(root, eps)
    files = [r["data/file_index"] for r in LeRobotDataset(root).episodes]   # a flush writes new files only
    assert files == ([0, 0, 1, 2] if crash == "in_flush_after_episodes" else [0, 0, 1, 1])


def test_files_roll_over_at_their_size_limits(tmp_path):
    """With limits below one episode, every commit flushes and every episode gets its own files, readable at once;
    an existing file is never rewritten."""
    root = tmp_path / "ds"
    w, eps = _write(root, (4, 5, 6), data_files_size_in_mb=1e-6, video_files_size_in_mb=1e-6)
    assert readable_episodes(root) == 3 and not (root / ".staging").exists()
    rows = LeRobotDataset(root).episodes
    assert [(r["data/file_index"], r[f"videos/{CAMS[0]}/file_index"], r[f"videos/{CAMS[0]}/from_timestamp"])
            for r in rows] == [(0, 0, 0.0), (1, 1, 0.0), (2, 2, 0.0)]
    first = (root / "data/chunk-000/file-000.parquet").read_bytes()
    w.finalize()
    assert (root / "data/chunk-000/file-000.parquet").read_bytes() == first
    _check_consistent(root, eps)


def test_other_encoder_settings_start_a_new_video_file(tmp_path):
    root = tmp_path / "ds"
    w, eps = _write(root, (4,))
    w2 = DatasetWriter(root, kitchen_features(32), preset="ultrafast")   # a resumed run with another preset
    eps += [synthetic_episode(np.random.default_rng(3), 5, 32)]
    w2.add_episode(eps[1], "task 1")
    w2.finalize()
    assert [r[f"videos/{CAMS[0]}/file_index"] for r in LeRobotDataset(root).episodes] == [0, 1]
    assert [r["data/file_index"] for r in LeRobotDataset(root).episodes] == [0, 0]
    _check_consistent(root, eps, presets={1: "ultrafast"})


def test_the_format_is_chosen_once(tmp_path):
    w, _ = _write(tmp_path / "v3", (3,))
    w.finalize()
    with pytest.raises(DatasetError) as e:
        DatasetWriter(tmp_path / "v3", kitchen_features(32), dataset_format="v2.1")
    assert "existing dataset is v3.0, not v2.1" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ValueError, match="dataset_format must be one of"):
        DatasetWriter(tmp_path / "x", kitchen_features(32), dataset_format="v3")
    w, _ = _write(tmp_path / "v21", (3,), dataset_format="v2.1")
    assert DatasetWriter(tmp_path / "v21").format == "v2.1" and (tmp_path / "v21/meta/episodes.jsonl").is_file()


def test_yuv420p_by_default_and_odd_sizes_refused(tmp_path):
    feats = kitchen_features(64)
    assert all(feats[c]["info"]["video.pix_fmt"] == "yuv420p" for c in CAMS) and video.DEFAULT_PIX_FMT == "yuv420p"
    assert video.auto_pix_fmt(64) == video.auto_pix_fmt(256) == "yuv420p"
    w, _ = _write(tmp_path / "ds", (3,))
    w.finalize()
    with av.open(str(tmp_path / f"ds/videos/{CAMS[0]}/chunk-000/file-000.mp4")) as c:
        s = c.streams.video[0]
        assert (s.codec_context.name, s.codec_context.pix_fmt, s.profile) == ("h264", "yuv420p", "High")
    for bad in (lambda: kitchen_features(63), lambda: video.auto_pix_fmt(63),
                lambda: video.VideoEncoder(tmp_path / "o.mp4", 63, 64)):
        with pytest.raises(ValueError, match="odd|even"):
            bad()
    odd = {**kitchen_features(64), CAMS[0]: {**feats[CAMS[0]], "shape": [63, 64, 3]}}
    with pytest.raises(ValueError, match="63x64 is odd"):
        DatasetWriter(tmp_path / "odd", odd)


def test_reads_a_dataset_lerobot_wrote():
    """tests/fixtures/lerobot_0.4.4_av1: written by lerobot 0.4.4's own API (AV1, its default codec; no
    modality.json) via benchmarks/lerobot_conformance.py; .written.npz holds what it was given."""
    written = np.load(FIXTURE.parent / "lerobot_0.4.4_av1.written.npz")
    ds = open_dataset(FIXTURE)
    assert type(ds) is LeRobotDataset and ds.v3 and ds.num_episodes == 2 and ds.fps == 20.0
    ds.validate(videos=True)
    for i in range(2):
        low = ds.read_lowdim(i)
        for key in ("observation.state", "action"):
            assert low[key].dtype == np.float32 and np.array_equal(low[key], written[f"{i}/{key}"])
        assert [ds.tasks[int(t)] for t in low["task_index"]] == written[f"{i}/task"].tolist()
        for c in CAMS:
            frames = ds.read_video(i, c)
            assert frames.shape == written[f"{i}/{c}"].shape and psnr(frames, written[f"{i}/{c}"]) > 25
    with DataLoader(FIXTURE, batch_size=4, horizon=3, num_workers=1) as dl:
        b = next(dl)
        assert b["images"].shape == (4, 2, 32, 32, 3) and b["state"].shape == (4, 16)
        assert set(b["instruction"]) <= {"task 0", "task 1"} and set(b["task_name"]) == {FIXTURE.name}
        stats = dl.stats()   # lerobot's stats.json (its quantiles included)
        assert stats["action"]["mean"].shape == (12,) and "q01" in stats["action"]


def _fixture_copy(tmp_path, edit):
    root = tmp_path / "ds"
    shutil.copytree(FIXTURE, root)
    info = json.loads((root / "meta/info.json").read_text())
    edit(info)
    (root / "meta/info.json").write_text(json.dumps(info))
    return root


@pytest.mark.parametrize("case", ["no_action", "no_state", "state_7d", "no_camera", "no_video_path"])
def test_a_missing_or_unusable_feature_is_a_one_line_error(tmp_path, case):
    edits = {"no_action": lambda i: i["features"].pop("action"),
             "no_state": lambda i: i["features"].pop("observation.state"),
             "state_7d": lambda i: i["features"]["observation.state"].update(shape=[7]),
             "no_camera": lambda i: i["features"].pop(CAMS[1]),
             "no_video_path": lambda i: i.pop("video_path")}
    want = {"no_action": "field 'action': feature missing (features: [",
            "no_state": "field 'observation.state': feature missing",
            "state_7d": "field 'observation.state': 7 dims, the loader needs 16",
            "no_camera": "unknown camera", "no_video_path": "field 'video_path': key missing"}
    root = _fixture_copy(tmp_path, edits[case])
    with pytest.raises(DatasetError) as e:
        DataLoader(root, batch_size=2, num_workers=1)
    msg = str(e.value)
    assert want[case] in msg and "meta/info.json" in msg and "\n" not in msg, msg


def test_an_episode_row_without_its_video_span_names_the_column(tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(FIXTURE, root)
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    pq.write_table(table.drop_columns([f"videos/{CAMS[0]}/to_timestamp"]), path)
    with pytest.raises(DatasetError, match=rf"field 'videos/{CAMS[0]}/to_timestamp': episode 0: column missing"):
        LeRobotDataset(root)
