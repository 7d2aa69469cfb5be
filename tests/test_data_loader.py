"""DataLoader: batch layout, chunk padding / masks at episode ends, determinism, resume, coverage."""
import numpy as np
import pytest

from dem_jax.data import open_dataset
from dem_jax.data.loader import DataLoader
from dem_jax.data.synthetic import make_synthetic_dataset


@pytest.fixture(scope="module")
def two_datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("loader")
    make_synthetic_dataset(root / "a", num_episodes=4, length=(5, 9), size=16, seed=0,
                           tasks=("open the drawer", "shut the fridge"))
    make_synthetic_dataset(root / "b", num_episodes=3, length=(4, 7), size=16, seed=1,
                           tasks=("shut the fridge", "turn on the tap"))
    return [root / "a", root / "b"]


def _raw(paths):
    """{(dataset, episode): (state, action, frames [T,K,S,S,3], instruction)} read directly."""
    out = {}
    for di, p in enumerate(paths):
        ds = open_dataset(p)
        for i in range(ds.num_episodes):
            low = ds.read_lowdim(i)
            frames = np.stack([ds.read_video(i, ds.camera_key(c))
                               for c in ("robot0_agentview_left", "robot0_eye_in_hand")], 1)
            out[(di, i)] = (low["observation.state"], low["action"], frames,
                            ds.tasks[int(low["task_index"][0])])
    return out


def test_batches_match_the_data_with_padding_at_episode_ends(two_datasets):
    raw = _raw(two_datasets)
    horizon = 6  # longer than some episodes: padding and masks are exercised
    with DataLoader(two_datasets, batch_size=5, horizon=horizon, seed=3, shard_episodes=2) as dl:
        assert dl.num_frames == sum(len(v[0]) for v in raw.values())
        seen = []
        for _ in range(dl.batches_per_epoch):
            b = next(dl)
            assert b["images"].shape == (5, 2, 16, 16, 3) and b["images"].dtype == np.uint8
            assert b["state"].shape == (5, 16) and b["state"].dtype == np.float32
            assert b["actions"].shape == (5, horizon, 12) and b["action_mask"].dtype == bool
            assert b["task_index"].dtype == np.int32 and len(b["instruction"]) == 5
            for j in range(5):
                di, i, length, _ = dl.episodes[b["episode_index"][j]]
                state, action, frames, text = raw[(di, i)]
                t = int(b["frame_index"][j])
                seen.append((di, i, t))
                np.testing.assert_array_equal(b["state"][j], state[t])
                np.testing.assert_array_equal(b["images"][j], frames[t])
                valid = np.arange(t, t + horizon) < length
                np.testing.assert_array_equal(b["action_mask"][j], valid)
                np.testing.assert_array_equal(b["actions"][j][valid], action[t:t + horizon])
                # past the end: the last action repeated
                np.testing.assert_array_equal(b["actions"][j][~valid],
                                              np.broadcast_to(action[-1], (int((~valid).sum()), 12)))
                assert b["instruction"][j] == text == dl.instructions[b["task_index"][j]]
        # one epoch visits every frame at most once (all but the dropped remainder)
        assert len(set(seen)) == len(seen) == dl.batches_per_epoch * 5
    # the instruction table is shared across datasets: "shut the fridge" appears once
    assert dl.instructions.count("shut the fridge") == 1


def test_last_frame_has_one_valid_action(two_datasets):
    with DataLoader(two_datasets[0], batch_size=4, horizon=4, seed=0) as dl:
        found = False
        for _ in range(3 * dl.batches_per_epoch):
            b = next(dl)
            for j in range(4):
                length = dl.episodes[b["episode_index"][j]][2]
                if b["frame_index"][j] == length - 1:
                    assert b["action_mask"][j].tolist() == [True, False, False, False]
                    found = True
        assert found


def test_deterministic_and_resumable(two_datasets):
    kw = dict(batch_size=4, horizon=3, seed=7, shard_episodes=3, num_workers=2)
    with DataLoader(two_datasets, **kw) as a, DataLoader(two_datasets, **kw) as b:
        seq_a = [next(a) for _ in range(12)]  # crosses an epoch boundary
        seq_b = [next(b) for _ in range(12)]
        for x, y in zip(seq_a, seq_b):
            for k in ("images", "state", "actions", "action_mask", "task_index"):
                np.testing.assert_array_equal(x[k], y[k])
        with DataLoader(two_datasets, **kw) as c:
            for _ in range(5):
                next(c)
            saved = c.state_dict()
            expected = [next(c) for _ in range(4)]
        with DataLoader(two_datasets, **kw) as d:
            d.load_state_dict(saved)
            for e in expected:
                got = next(d)
                np.testing.assert_array_equal(got["images"], e["images"])
                np.testing.assert_array_equal(got["actions"], e["actions"])
    with DataLoader(two_datasets, **{**kw, "seed": 8}) as other:
        assert not np.array_equal(next(other)["state"], seq_a[0]["state"])


def test_epochs_reshuffle_and_cover_all_frames(two_datasets):
    with DataLoader(two_datasets[1], batch_size=1, horizon=1, seed=0, shard_episodes=1) as dl:
        n = dl.num_frames
        e0 = [(int(b["episode_index"][0]), int(b["frame_index"][0])) for b in (next(dl) for _ in range(n))]
        e1 = [(int(b["episode_index"][0]), int(b["frame_index"][0])) for b in (next(dl) for _ in range(n))]
    assert len(set(e0)) == n and set(e0) == set(e1) and e0 != e1


def test_resize_to_model_resolution(two_datasets):
    with DataLoader(two_datasets, batch_size=3, image_size=32, seed=0) as dl:
        assert next(dl)["images"].shape == (3, 2, 32, 32, 3)
    with DataLoader(two_datasets, batch_size=3, image_size=8, cameras=["robot0_eye_in_hand"]) as dl:
        assert next(dl)["images"].shape == (3, 1, 8, 8, 3)


def test_stats_pooled_over_datasets(two_datasets):
    with DataLoader(two_datasets, batch_size=2) as dl:
        st = dl.stats()["action"]
    allact = np.concatenate([v[1] for v in _raw(two_datasets).values()]).astype(np.float64)
    np.testing.assert_allclose(st["mean"], allact.mean(0), atol=1e-6)
    np.testing.assert_allclose(st["std"], allact.std(0, ddof=1), atol=1e-6)
    assert st["constant"][4] and not st["constant"][0]


def test_decoded_episodes_are_kept_across_epochs(two_datasets):
    """With room to keep them, every episode is decoded once over three epochs and the batches are those of a
    loader that decodes anew each epoch; with room for one episode, later epochs decode again."""
    kw = dict(batch_size=3, horizon=4, seed=5, shard_episodes=2, num_workers=2)
    with DataLoader(two_datasets, keep_gb=1.0, **kw) as kept, DataLoader(two_datasets, keep_gb=0, **kw) as fresh:
        n = 3 * kept.batches_per_epoch + 1  # into the fourth epoch
        for _ in range(n):
            a, b = next(kept), next(fresh)
            for k in ("images", "state", "actions", "action_mask", "task_index", "frame_index"):
                np.testing.assert_array_equal(a[k], b[k])
        assert kept.decoded == len(kept.episodes)
        assert fresh.decoded >= 3 * len(fresh.episodes)
    one = int(max(e[2] for e in kept.episodes)) * 2 * 16 * 16 * 3 / 1e9  # the longest episode's frames [GB]
    with DataLoader(two_datasets, keep_gb=one, **kw) as small:
        for _ in range(2 * small.batches_per_epoch + 1):
            next(small)
        assert small.decoded > len(small.episodes)
        assert small._kept_total <= one * 1e9 and len(small._kept) >= 1
