"""A synthetic dataset in exactly the NVIDIA Kitchen-Demos layout loads through the same loader."""
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dem_jax.data import KitchenDemosDataset, find_datasets, open_dataset
from dem_jax.data.kitchen_demos import ACTION_LAYOUT, EMBODIMENT, STATE_LAYOUT
from dem_jax.data.loader import DataLoader
from dem_jax.data.stats import feature_stats, stats_to_json
from dem_jax.data.synthetic import synthetic_frames
from dem_jax.data.video import encode_video, video_info

CAMS = ("robot0_eye_in_hand", "robot0_agentview_left", "robot0_agentview_right")
# Stored vector orders differ from the canonical ones (the converter's raw action order).
RAW_STATE = ("gripper_qpos", "base_position", "base_rotation", "end_effector_position_relative",
             "end_effector_rotation_relative")
RAW_ACTION = ("end_effector_position", "end_effector_rotation", "gripper_close", "base_motion",
              "control_mode")


def _block(order, layout, key):
    sizes, out, start = dict(layout), {}, 0
    for name in order:
        out[name] = {"original_key": key, "start": start, "end": start + sizes[name]}
        start += sizes[name]
    return out


def build_kitchen_demos(root, lengths=(7, 5), size=16, seed=0):
    """Write a Kitchen-Demos-layout dataset by hand (pyarrow list<double> columns, HF-datasets
    style; yuv420p mp4; modality.json / embodiment.json); returns the raw arrays."""
    rng = np.random.default_rng(seed)
    (root / "meta").mkdir(parents=True)
    tasks = ["open the left drawer", "OpenDrawer"]
    raw, total = [], 0
    for e, t in enumerate(lengths):
        state = rng.normal(size=(t, 16))
        action = rng.normal(size=(t, 12))
        cols = {"observation.state": pa.array(list(state), pa.list_(pa.float64())),
                "action": pa.array(list(action), pa.list_(pa.float64())),
                "timestamp": pa.array(np.arange(t) / 20.0, pa.float32()),
                "annotation.human.task_description": pa.array(np.zeros(t, np.int64)),
                "annotation.human.task_name": pa.array(np.ones(t, np.int64)),
                "task_index": pa.array(np.zeros(t, np.int64)),
                "frame_index": pa.array(np.arange(t)), "episode_index": pa.array(np.full(t, e)),
                "index": pa.array(total + np.arange(t)),
                "next.reward": pa.array(np.zeros(t, np.float32)),
                "next.done": pa.array(np.arange(t) == t - 1)}
        path = root / f"data/chunk-000/episode_{e:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(cols), path)
        frames = {}
        for cam in CAMS:
            frames[cam] = synthetic_frames(rng, t, size)
            vpath = root / f"videos/chunk-000/observation.images.{cam}/episode_{e:06d}.mp4"
            vpath.parent.mkdir(parents=True, exist_ok=True)
            encode_video(vpath, frames[cam], crf=4)
        raw.append((state, action, frames))
        total += t

    def scalar(dt):
        return {"dtype": dt, "shape": [1], "names": None}
    features = {f"observation.images.{c}": {"dtype": "video", "shape": [size, size, 3],
                                            "names": ["height", "width", "channel"],
                                            "info": video_info(size, size, 20)} for c in CAMS}
    features.update({"observation.state": {"dtype": "float64", "shape": [16], "names": None},
                     "action": {"dtype": "float64", "shape": [12], "names": None},
                     "annotation.human.task_description": scalar("int64"),
                     "annotation.human.task_name": scalar("int64"), "next.reward": scalar("float32"),
                     "next.done": scalar("bool"), "timestamp": scalar("float32"),
                     "frame_index": scalar("int64"), "episode_index": scalar("int64"),
                     "index": scalar("int64"), "task_index": scalar("int64")})
    info = {"codebase_version": "v2.0", "robot_type": "PandaOmron", "total_episodes": len(lengths),
            "total_frames": total, "total_tasks": 2, "total_videos": 3 * len(lengths),
            "total_chunks": 1, "chunks_size": 1000, "fps": 20, "splits": {"train": "0:2"},
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            "features": features}
    modality = {"state": _block(RAW_STATE, STATE_LAYOUT, "observation.state"),
                "action": _block(RAW_ACTION, ACTION_LAYOUT, "action"),
                "video": {c: {"original_key": f"observation.images.{c}"} for c in CAMS},
                "annotation": {"human.task_description": {"original_key": "task_index"}}}
    all_state = np.concatenate([r[0] for r in raw])
    all_action = np.concatenate([r[1] for r in raw])
    meta = {"info.json": info, "modality.json": modality, "embodiment.json": EMBODIMENT,
            "stats.json": stats_to_json({"observation.state": feature_stats(all_state),
                                         "action": feature_stats(all_action)})}
    for name, obj in meta.items():
        (root / "meta" / name).write_text(json.dumps(obj))
    (root / "meta/tasks.jsonl").write_text("".join(
        json.dumps({"task_index": i, "task": s}) + "\n" for i, s in enumerate(tasks)))
    (root / "meta/episodes.jsonl").write_text("".join(
        json.dumps({"episode_index": e, "tasks": tasks, "length": t}) + "\n"
        for e, t in enumerate(lengths)))
    return raw


def _perm(order, layout):
    sizes, start, where = dict(layout), 0, {}
    for name in order:
        where[name] = np.arange(start, start + sizes[name])
        start += sizes[name]
    return np.concatenate([where[name] for name, _ in layout])


def test_kitchen_demos_layout_through_the_loader(tmp_path):
    root = tmp_path / "target/atomic/OpenDrawer/20250101/lerobot"
    raw = build_kitchen_demos(root)
    assert find_datasets(tmp_path) == [root]
    ds = open_dataset(root)
    assert isinstance(ds, KitchenDemosDataset) and ds.embodiment["robot_type"] == "PandaOmron"
    sp, ap = _perm(RAW_STATE, STATE_LAYOUT), _perm(RAW_ACTION, ACTION_LAYOUT)
    low = ds.read_lowdim(0)
    np.testing.assert_array_equal(low["observation.state"], raw[0][0][:, sp])
    np.testing.assert_array_equal(low["action"], raw[0][1][:, ap])
    assert low["action"].dtype == np.float64
    st = ds.stats()
    np.testing.assert_allclose(st["action"]["mean"],
                               np.concatenate([r[1] for r in raw])[:, ap].mean(0), atol=1e-12)
    with DataLoader(find_datasets(tmp_path), batch_size=4, horizon=3, seed=0) as dl:
        assert dl.instructions[:1] == ["open the left drawer"]
        for _ in range(dl.batches_per_epoch):
            b = next(dl)
            assert b["images"].shape == (4, 2, 16, 16, 3) and b["state"].dtype == np.float32
            for j in range(4):
                e, t = int(b["episode_index"][j]), int(b["frame_index"][j])
                state, action, frames = raw[e]
                np.testing.assert_array_equal(b["state"][j], state[t, sp].astype(np.float32))
                np.testing.assert_array_equal(b["actions"][j][b["action_mask"][j]],
                                              action[t:t + 3, ap].astype(np.float32))
                # camera 0 = scene = agentview_left, camera 1 = wrist = eye_in_hand
                for k, cam in enumerate(("robot0_agentview_left", "robot0_eye_in_hand")):
                    err = np.abs(b["images"][j, k].astype(int) - frames[cam][t].astype(int)).mean()
                    assert err < 8.0, (cam, err)
                assert b["instruction"][j] == "open the left drawer"
        assert b["task_name"][0] == "OpenDrawer"
    with DataLoader(root, batch_size=2, image_size=32,
                    cameras=["robot0_agentview_right", "robot0_agentview_left",
                             "robot0_eye_in_hand"]) as dl:
        assert next(dl)["images"].shape == (2, 3, 32, 32, 3)
