"""dem_jax.data.collect (the per-task form) against a tiny fake env honouring the `envs` contract (docs/interfaces.md)."""
import json
from dataclasses import dataclass, field

import jax
import numpy as np
import pytest

import envs
from envs.paraphrases import load_paraphrases

from dem_jax.data import LeRobotDataset, collect, collect_loop
from dem_jax.data.loader import DataLoader


@dataclass
class FakeState:
    obs: dict
    reward: np.ndarray
    done: np.ndarray
    metrics: dict
    info: dict = field(default_factory=dict)


class FakeEnv:
    """N worlds; world i succeeds after ``goal[i]`` steps, or never when goal[i] > horizon."""

    horizon, control_dt = 10, 0.05

    def __init__(self, num_worlds=4, resolution=16, crash_at_call=None, goals=None):
        self.n, self.s, self.crash_at_call, self.calls = num_worlds, resolution, crash_at_call, 0
        self.goals = goals

    def _obs(self, seed, t):
        img = (np.arange(self.s * self.s * 3).reshape(self.s, self.s, 3) + seed[:, None, None, None]
               * 17 + t[:, None, None, None] * 5) % 200
        images = np.stack([img, 255 - img], 1).astype(np.uint8)
        state = np.concatenate([seed[:, None] + t[:, None] * 0.1 + np.zeros((self.n, 15)),
                                t[:, None] * 1.0], 1).astype(np.float32)
        return {"images": images, "state": state}

    def reset(self, key):
        seed = np.asarray(jax.random.randint(key, (self.n,), 0, 1000))
        goal = 3 + seed % 9 if self.goals is None else np.asarray(self.goals)  # > 10: never succeeds
        t = np.zeros(self.n, np.int64)
        return FakeState(self._obs(seed, t), np.zeros(self.n, np.float32), np.zeros(self.n, bool),
                         {"success": np.zeros(self.n, bool)}, {"seed": seed, "goal": goal, "step": t})

    def step(self, state, action):
        self.calls += 1
        if self.crash_at_call is not None and self.calls == self.crash_at_call:
            raise KeyboardInterrupt("simulated crash")
        assert action.shape == (self.n, 12)
        t = state.info["step"] + 1
        success = t >= state.info["goal"]
        return FakeState(self._obs(state.info["seed"], t), success.astype(np.float32), success,
                         {"success": success}, {**state.info, "step": t})

    def instruction(self, state):
        return [f"Open the drawer under the {'sink' if s % 2 else 'stove'}." for s in state.info["seed"]]


def fake_act(state, key):
    return np.tile(state.obs["state"][:, :12], 1) * 0.5


def collect_one(task, env, act, out, episodes, resolution, **kw):
    """The per-task form of one env: its task's summary."""
    return collect_loop.collect_env([task], env, act, out, episodes, resolution, mixed=False, **kw)[0]


def _episodes(root):
    """The committed episode rows of a dataset, either format (v3.0: flushed and still staged)."""
    from dem_jax.data.writer import DatasetWriter
    return DatasetWriter(root).episodes


def test_collect_keeps_successes_and_resumes_without_duplicates(tmp_path):
    env = FakeEnv()
    s1 = collect_one("OpenDrawer", env, fake_act, tmp_path, episodes=5, resolution=16,
                              seed=0, progress=False)
    root = tmp_path / "OpenDrawer"
    assert s1["episodes"] == 5 and s1["new_episodes"] == 5 and s1["worlds"] >= 5
    assert s1["record_s"] > 0 and s1["sim_s"] >= 0 and s1["sim_s"] + s1["record_s"] <= s1["seconds"] + 0.01
    ds = LeRobotDataset(root)
    ds.validate(videos=True)
    train = load_paraphrases()["OpenDrawer"]
    for i, row in enumerate(ds.episodes):
        side = "sink" if "sink" in row["env_instruction"] else "stove"
        phrase = train.train[row["paraphrase_index"]]
        assert row["tasks"] == [train.fill(phrase, side)] and row["task_name"] == "OpenDrawer"
        low = ds.read_lowdim(i, ("next.done",))
        # kept episodes end with the step that reached success; length = the world's goal
        assert low["next.done"].tolist() == [False] * (row["length"] - 1) + [True]
        assert low["observation.state"][:, 15].tolist() == list(range(row["length"]))
    assert (root / "meta/stats.json").is_file()

    s2 = collect_one("OpenDrawer", env, fake_act, tmp_path, episodes=9, resolution=16,
                              seed=0, progress=False)
    assert s2["episodes"] == 9 and s2["new_episodes"] == 4
    rows = _episodes(root)
    assert [r["episode_index"] for r in rows] == list(range(9))
    keys = {(r["batch"], r["world"]) for r in rows}
    assert len(keys) == 9
    ds = LeRobotDataset(root)
    firsts = {ds.read_lowdim(i)["observation.state"][0].tobytes() for i in range(9)}
    assert len(firsts) == 9  # no episode content repeated across runs
    with DataLoader(root, batch_size=4, horizon=3) as dl:
        b = next(dl)
        assert b["images"].shape == (4, 2, 16, 16, 3)
        assert all(text in ds.tasks.values() for text in b["instruction"])


def test_crash_mid_batch_then_resume(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        collect_one("OpenDrawer", FakeEnv(crash_at_call=17), fake_act, tmp_path,
                             episodes=6, resolution=16, progress=False)
    root = tmp_path / "OpenDrawer"
    done_before = len(_episodes(root))
    s = collect_one("OpenDrawer", FakeEnv(), fake_act, tmp_path, episodes=6,
                             resolution=16, progress=False)
    assert s["episodes"] == 6 and s["new_episodes"] == 6 - done_before
    ds = LeRobotDataset(root)
    ds.validate(videos=True)
    assert len({(r["batch"], r["world"]) for r in ds.episodes}) == 6
    assert not any((root / ".tmp").glob("*")) if (root / ".tmp").exists() else True


def test_patience_drops_stragglers(tmp_path):
    env = FakeEnv(goals=[3, 4, 3, 50])
    s = collect_one("OpenDrawer", env, fake_act, tmp_path, episodes=10, resolution=16,
                             progress=False, patience=1.5, max_batches=1)
    assert s["episodes"] == 3 and env.calls == 7  # stops once step 7 > 1.5 x longest kept (4)
    env = FakeEnv(goals=[3, 4, 3, 50])
    collect_one("OpenDrawer", env, fake_act, tmp_path / "b", episodes=10, resolution=16,
                         progress=False, patience=0, max_batches=1)
    assert env.calls == FakeEnv.horizon
    env = FakeEnv(goals=[3, 4, 3, 50])  # the batch also ends once enough episodes are kept
    collect_one("OpenDrawer", env, fake_act, tmp_path / "c", episodes=2, resolution=16,
                         progress=False, patience=0)
    assert env.calls == 3


def test_the_next_step_is_dispatched_before_a_steps_frames_are_recorded(tmp_path, monkeypatch):
    """The recording is pipelined: step t + 1 goes to the env (the device) before the host records step t."""
    from dem_jax.data.writer import EpisodeRecorder
    added, at_step, add = [0], [], EpisodeRecorder.add
    monkeypatch.setattr(EpisodeRecorder, "add", lambda self, step: (added.__setitem__(0, added[0] + 1),
                                                                    add(self, step))[1])

    class Env(FakeEnv):
        def step(self, state, action):
            at_step.append(added[0])  # frames recorded when step len(at_step) is dispatched
            return super().step(state, action)
    env = Env(goals=[3, 4, 3, 50])
    s = collect_one("OpenDrawer", env, fake_act, tmp_path, episodes=10, resolution=16, progress=False,
                             patience=0, max_batches=1)
    # one step after another would give [0, 4, 8, 12, 14, ...]: worlds 0 and 2 end after step 2, world 1 after 3
    assert at_step[:5] == [0, 0, 4, 8, 12] and len(at_step) == FakeEnv.horizon and s["episodes"] == 3
    assert added[0] == 3 + 4 + 3 + FakeEnv.horizon


def test_cli_runs_all_tasks_of_the_registry(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(envs, "TASKS", {"OpenDrawer": object, "CloseFridge": object}, raising=False)
    monkeypatch.setattr(envs, "make", lambda task, **kw: FakeEnv(kw["num_worlds"], kw["resolution"]),
                        raising=False)

    class Expert:
        act = staticmethod(fake_act)
    monkeypatch.setattr(envs, "expert", lambda task: Expert(), raising=False)
    monkeypatch.setattr(jax, "jit", lambda f: f)
    assert collect.main(["--tasks", "all", "--episodes", "3", "--out", str(tmp_path),
                         "--resolution", "16", "--num-worlds", "4", "--per-task"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    assert [x["task"] for x in lines[:2]] == ["OpenDrawer", "CloseFridge"]
    assert lines[-1]["new_episodes"] == 6
    fridge = LeRobotDataset(tmp_path / "CloseFridge")
    assert set(fridge.tasks.values()) - {"CloseFridge"} <= set(load_paraphrases()["CloseFridge"].train)
    with pytest.raises(SystemExit):
        collect.main(["--tasks", "NoSuchTask", "--out", str(tmp_path)])


def _fake_registry(monkeypatch):
    monkeypatch.setattr(envs, "TASKS", {"OpenDrawer": object, "CloseFridge": object, "OpenCabinet": object},
                        raising=False)

    def make(task, **kw):
        return FakeEnv(kw["num_worlds"], kw["resolution"])
    monkeypatch.setattr(envs, "make", make, raising=False)

    class Expert:
        act = staticmethod(fake_act)
    monkeypatch.setattr(envs, "expert", lambda task: Expert(), raising=False)
    monkeypatch.setattr(jax, "jit", lambda f: f)


def _dataset_rows(root):
    return [(e["length"], e["tasks"], e["batch"], e["world"]) for e in _episodes(root)]


def test_resume_refuses_another_kitchen_model(tmp_path, capsys):
    """meta/collect.json records the kitchen's fingerprint; a re-run on another kitchen may not append episodes
    (it may leave a finished dataset alone, with a note), and the trainer warns about such a dataset."""
    from types import SimpleNamespace

    from dem_jax.data.errors import DatasetError
    from dem_jax.training.data import kitchen_provenance, stale_datasets
    from envs import kitchen_mjcf

    env = FakeEnv()
    env.kit = SimpleNamespace(fingerprint="aaaaaaaaaaaa")
    collect_one("OpenDrawer", env, fake_act, tmp_path, episodes=3, resolution=16, progress=False)
    root = tmp_path / "OpenDrawer"
    assert collect_loop.dataset_kitchen(root) == "aaaaaaaaaaaa"
    env.kit = SimpleNamespace(fingerprint="bbbbbbbbbbbb")
    with pytest.raises(DatasetError, match="recorded on kitchen model aaaaaaaaaaaa, the current kitchen is bbbb"):
        collect_one("OpenDrawer", env, fake_act, tmp_path, episodes=6, resolution=16, progress=False)
    assert len(_episodes(root)) == 3
    s = collect_one("OpenDrawer", env, fake_act, tmp_path, episodes=3, resolution=16, progress=False)
    assert s["new_episodes"] == 0 and "it is complete, so nothing is added" in capsys.readouterr().err
    # a dataset collected before fingerprints were recorded
    state = root / "meta/collect.json"
    state.write_text(json.dumps({k: v for k, v in json.loads(state.read_text()).items() if k != "kitchen"}))
    assert collect_loop.dataset_kitchen(root) == ""
    with pytest.raises(DatasetError, match=r"kitchen model \(older, not recorded\)"):
        collect_one("OpenDrawer", env, fake_act, tmp_path, episodes=6, resolution=16, progress=False)
    assert collect_loop.dataset_kitchen(tmp_path) is None  # not a collected dataset

    current = kitchen_mjcf.build().fingerprint
    prov = kitchen_provenance([root, tmp_path])
    assert prov == {"kitchen": current, "datasets": {str(root): ""}} and stale_datasets(prov, current) == [str(root)]
    assert "1 of 1 datasets were recorded on another kitchen model" in capsys.readouterr().out
    state.write_text(json.dumps({"kitchen": current}))
    prov = kitchen_provenance([root])
    assert stale_datasets(prov, current) == [] and "warning" not in capsys.readouterr().out
    assert stale_datasets(prov, "0123456789ab") == [str(root)]


def test_kitchen_fingerprint_follows_the_model_not_the_install_path(tmp_path, monkeypatch):
    from envs import kitchen_mjcf, robot

    fp = kitchen_mjcf.build().fingerprint
    assert len(fp) == 12 and int(fp, 16) >= 0
    assert kitchen_mjcf.build.__wrapped__().fingerprint == fp
    assert kitchen_mjcf.build.__wrapped__(timestep=0.005).fingerprint != fp   # another physics option
    link = tmp_path / "assets"
    link.symlink_to(robot.robosuite_assets())
    monkeypatch.setattr(robot, "robosuite_assets", lambda: str(link))
    assert kitchen_mjcf.build.__wrapped__().fingerprint == fp   # the same model from another install path


def test_training_on_collected_data_records_its_kitchen(tmp_path):
    """make_data (data.source lerobot) writes <workdir>/data_kitchen.json: each dataset's recorded kitchen."""
    from types import SimpleNamespace

    from dem_jax.training.config_loader import load_config
    from dem_jax.training.data import DATA_KITCHEN, make_data
    from envs import kitchen_mjcf

    env = FakeEnv()
    env.kit = SimpleNamespace(fingerprint=kitchen_mjcf.build().fingerprint)
    collect_one("OpenDrawer", env, fake_act, tmp_path / "data", episodes=3, resolution=16, progress=False)
    config = load_config("dem.py:test", ["data.source=lerobot", f"data.dataset_dir={tmp_path / 'data'}"])
    config.data.tasks = ("OpenDrawer",)
    source = make_data(config, 2, tmp_path / "run")[0]
    try:
        prov = json.loads((tmp_path / "run" / DATA_KITCHEN).read_text())
        assert prov == {"kitchen": env.kit.fingerprint, "datasets": {str(tmp_path / "data" / "OpenDrawer"):
                                                                      env.kit.fingerprint}}
    finally:
        source.close()


def test_an_encode_pool_writes_the_same_files(tmp_path):
    """Recording a step's worlds in parallel (``encode_pool``) gives the same episodes, videos and tables as one
    world after another: each world has its own encoders, and commits stay in world order."""
    from concurrent.futures import ThreadPoolExecutor

    def files(root):
        return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
                if p.is_file() and p.suffix in (".mp4", ".parquet", ".jsonl") and p.name != "stats.json"}

    collect_one("OpenDrawer", FakeEnv(num_worlds=6), fake_act, tmp_path / "serial", episodes=8,
                         resolution=16, progress=False)
    with ThreadPoolExecutor(3) as pool:
        s = collect_one("OpenDrawer", FakeEnv(num_worlds=6), fake_act, tmp_path / "pool", episodes=8,
                        resolution=16, progress=False, encode_pool=pool)
    assert s["episodes"] == 8
    serial = files(tmp_path / "serial" / "OpenDrawer")
    batches = len({r["batch"] for r in _episodes(tmp_path / "serial" / "OpenDrawer")})
    assert batches == 2 and sum(k.endswith(".mp4") for k in serial) == 2 * batches   # v3.0: a file per batch
    other = files(tmp_path / "pool" / "OpenDrawer")
    assert serial.keys() == other.keys()
    assert [k for k in serial if serial[k] != other[k] and not k.endswith(".mp4")] == []   # tables bit-exact
    # videos: libx264 is not bit-reproducible from run to run in one long test process (a 2026-12-24 CPU: one
    # video of four differed between the pool and the serial run, inside the full suite only); the same frames in
    # the same order instead: every decoded frame of the pool's file is nearest to the serial file's frame at its
    # own index (another world's or step's frame would be nearer to its own)
    from dem_jax.data.video import decode_video
    for k in (k for k in serial if k.endswith(".mp4") and serial[k] != other[k]):
        a, b = (decode_video(tmp_path / d / "OpenDrawer" / k).astype(np.float64) for d in ("serial", "pool"))
        assert a.shape == b.shape, k
        mse = ((b[:, None] - a[None]) ** 2).mean(axis=(2, 3, 4))   # [pool frame, serial frame]
        assert np.all(mse.diagonal() <= mse.min(axis=1)), k


def test_preset_reaches_the_videos_and_a_bad_one_is_refused(tmp_path, monkeypatch, capsys):
    """``--preset`` is libx264's speed preset of every recorded video (x264 writes its settings into the stream:
    ultrafast turns CABAC off, veryfast keeps it); an unknown preset is refused by argparse and VideoEncoder."""
    from dem_jax.data.video import VideoEncoder
    _fake_registry(monkeypatch)
    for preset in ("ultrafast", "veryfast"):
        assert collect.main(["--tasks", "OpenDrawer", "--episodes", "2", "--out", str(tmp_path / preset),
                             "--resolution", "16", "--num-worlds", "4", "--preset", preset, "--per-task"]) == 0
        videos = sorted((tmp_path / preset / "OpenDrawer").rglob("*.mp4"))
        assert len(videos) == 2   # v3.0: one file per camera
        want = b"cabac=0" if preset == "ultrafast" else b"cabac=1"
        assert all(want in v.read_bytes() for v in videos), preset
    with pytest.raises(SystemExit):
        collect.main(["--tasks", "OpenDrawer", "--out", str(tmp_path), "--preset", "warp9"])
    assert "invalid choice: 'warp9'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="preset must be one of libx264's"):
        VideoEncoder(tmp_path / "x.mp4", 16, 16, preset="warp9")


def test_perturbed_collection_records_the_experts_action_and_steps_the_offset_one(tmp_path):
    """DART-style data (collect --perturb): the dataset holds the expert's actions, the env stepped them plus an
    offset on the base velocities and ee position delta only, held for PERTURB_HOLD steps."""
    from dem_jax.data.collect import PERTURB_HOLD, perturbed

    def small_act(state, key):   # inside [-1, 1] with room: the offset is never clipped here
        return np.tanh(fake_act(state, key)) * 0.05

    class Logging(FakeEnv):
        stepped = []

        def step(self, state, action):
            self.stepped.append((np.asarray(state.info["step"]), small_act(state, None), np.asarray(action)))
            return super().step(state, action)

    env = Logging(num_worlds=3, goals=[10, 10, 10])
    collect_one("OpenDrawer", env, perturbed(small_act, 0.3, 0.1), tmp_path, 3, 16, progress=False)
    ds = LeRobotDataset(tmp_path / "OpenDrawer")
    recorded = np.concatenate([ds.read_lowdim(i)["action"] for i in range(3)])
    clean = np.concatenate([np.stack([c[w] for _, c, _ in env.stepped]) for w in range(3)])
    np.testing.assert_allclose(recorded, clean, rtol=0, atol=1e-6)   # what the expert asked for, not the offset
    off = np.stack([x - c for _, c, x in env.stepped], 1)             # [3 worlds, 10 steps, 12]
    moved = np.abs(off) > 1e-6
    assert moved[..., 0:3].all() and moved[..., 5:8].all() and not moved[..., [3, 4, 8, 9, 10, 11]].any()
    assert PERTURB_HOLD >= 10 and np.allclose(off[:, 1:], off[:, :1])   # one offset per world for the hold
    assert not np.allclose(off[0], off[1])                              # each world its own
