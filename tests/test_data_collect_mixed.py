"""dem_jax.data.collect's mixed form (the default: one env for all tasks) against a fake mixed env honouring the
`envs` contract."""
import json

import jax
import numpy as np
import pytest

import envs

from dem_jax.data import DatasetWriter, LeRobotDataset, collect, collect_loop
from dem_jax.data.lerobot import STATE_KEY, readable_episodes

TASKS = ("OpenDrawer", "CloseFridge", "OpenCabinet")


class FakeMixedEnv:
    """N worlds over ``tasks``; world i (task k) succeeds after 2 + k + seed mod 5 steps, its images and state
    carry k (so a frame shows which task it belongs to)."""

    horizon, control_dt = 12, 0.05

    def __init__(self, tasks, num_worlds=6, resolution=16, crash_at_call=None):
        self.tasks, self.num_worlds, self.s, self.resets = list(tasks), num_worlds, resolution, []
        self.calls, self.crash_at_call = 0, crash_at_call

    def _state(self, info):
        k, t = info["task_id"], info["step"]
        img = np.broadcast_to((40 * k + 3 * t)[:, None, None, None, None], (self.num_worlds, 2, self.s, self.s, 3))
        state = np.concatenate([k[:, None] + np.zeros((self.num_worlds, 15)), t[:, None] * 1.0], 1)
        success = t >= info["goal"]
        return {"obs": {"images": img.astype(np.uint8), "state": state.astype(np.float32)},
                "reward": success.astype(np.float32), "done": success, "metrics": {"success": success},
                "info": info}

    def reset(self, key, task_ids=None):
        k = np.arange(self.num_worlds) % len(self.tasks) if task_ids is None else np.asarray(task_ids)
        seed = np.asarray(jax.random.randint(key, (self.num_worlds,), 0, 1000))
        self.resets.append(k.copy())
        return _State(**self._state({"task_id": k, "seed": seed, "goal": 2 + k + seed % 5,
                                     "step": np.zeros(self.num_worlds, np.int64)}))

    def step(self, state, action):
        self.calls += 1
        if self.calls == self.crash_at_call:
            raise KeyboardInterrupt("simulated crash")
        assert action.shape == (self.num_worlds, 12)
        return _State(**self._state({**state.info, "step": state.info["step"] + 1}))

    def instruction(self, state):
        return [f"do task {self.tasks[k]}" for k in state.info["task_id"]]


class _State:
    def __init__(self, obs, reward, done, metrics, info):
        self.obs, self.reward, self.done, self.metrics, self.info = obs, reward, done, metrics, info


def fake_act(state, key):
    return np.zeros((state.obs["state"].shape[0], 12), np.float32)


def mixed(tasks, env, out, episodes, **kw):
    """collect_env's mixed form at 16 px, no progress bar: the summaries."""
    return collect_loop.collect_env(tasks, env, fake_act, out, episodes, 16, mixed=True, progress=False, **kw)


def _rows(root):
    """The committed episode rows (v3.0: flushed and still staged), as the collector's resume sees them."""
    return DatasetWriter(root).episodes


def _patch_registry(monkeypatch, made):
    monkeypatch.setattr(envs, "TASKS", dict.fromkeys(TASKS, object), raising=False)

    def make(task, **kw):
        env = FakeMixedEnv(task if isinstance(task, list) else [task], kw["num_worlds"], kw["resolution"])
        made.append(env)
        return env

    class Expert:
        act = staticmethod(fake_act)
    monkeypatch.setattr(envs, "make", make, raising=False)
    monkeypatch.setattr(envs, "expert", lambda env: Expert(), raising=False)
    monkeypatch.setattr(jax, "jit", lambda f: f)


def test_one_env_fills_every_task_and_a_rerun_resumes(tmp_path, monkeypatch, capsys):
    """One env for 3 tasks: each dataset gets its task's episodes (its frames and state say so), worlds move to
    the tasks still short, and a re-run continues the shared batch counter without repeating a batch."""
    made = []
    _patch_registry(monkeypatch, made)
    args = ["--tasks", "all", "--out", str(tmp_path), "--resolution", "16", "--num-worlds", "6"]
    assert collect.main(args + ["--episodes", "4"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    assert len(made) == 1 and made[0].tasks == list(TASKS)   # one env for all tasks
    assert [x["episodes"] for x in lines[:3]] == [4, 4, 4] and lines[-1]["new_episodes"] == 12
    assert lines[-1]["sim_s"] >= 0 and "record_s" in lines[-1]
    for k, task in enumerate(TASKS):
        ds = LeRobotDataset(tmp_path / task)
        assert ds.num_episodes == 4
        rows = _rows(tmp_path / task)
        assert {r["task_name"] for r in rows} == {task}
        for i in range(4):
            state = ds.read_lowdim(i, (STATE_KEY,))[STATE_KEY]
            assert np.all(state[:, 0] == k)
        frames = ds.read_video(0, "observation.images.robot0_agentview_left")
        assert abs(float(frames[0].mean()) - 40 * k) < 3
    # a task that is done gets no more worlds: every reset after the first gives worlds only to tasks still short
    first_done = [len({int(r["batch"]) for r in _rows(tmp_path / t)}) for t in TASKS]
    assert max(first_done) >= 1
    batches = sorted({int(r["batch"]) for t in TASKS for r in _rows(tmp_path / t)})
    assert batches == list(range(len(made[0].resets)))
    assert json.loads((tmp_path / "OpenDrawer" / "meta" / "collect.json").read_text())["next_batch"] == len(batches)
    # resume with more episodes: new batches only, numbered on
    assert collect.main(args + ["--episodes", "6"]) == 0
    again = sorted({int(r["batch"]) for t in TASKS for r in _rows(tmp_path / t)})
    assert again[:len(batches)] == batches and len(again) > len(batches)
    for task in TASKS:
        rows = _rows(tmp_path / task)
        assert len(rows) == 6 and len({(r["batch"], r["world"]) for r in rows}) == 6


def test_worlds_follow_the_tasks_still_short(tmp_path):
    """With one task complete beforehand, the batches give all worlds to the other two (w mod 2)."""
    env = FakeMixedEnv(TASKS, num_worlds=4)
    mixed(["OpenDrawer"], FakeMixedEnv(["OpenDrawer"], 4), tmp_path, 3)
    summaries = mixed(list(TASKS), env, tmp_path, 3)
    assert [s["new_episodes"] for s in summaries] == [0, 3, 3] and {"sim_s", "record_s"} <= set(summaries[0])
    assert all(set(k.tolist()) <= {1, 2} for k in env.resets)
    assert collect_loop.world_tasks(["a", "b"], 5) == ["a", "b", "a", "b", "a"]
    with pytest.raises(ValueError, match="no task left"):
        collect_loop.world_tasks([], 3)


def test_a_crash_mid_batch_loses_nothing_committed_and_a_rerun_completes(tmp_path):
    """Ctrl-C in the middle of a mixed batch: the episodes committed before it stay (no partial episode; v3.0
    keeps the unfinished batch's episodes staged, readers see the finished batches), and a re-run fills every task
    from new batches."""
    env = FakeMixedEnv(TASKS, num_worlds=6, crash_at_call=6)  # step 5 is dispatched before step 4 is recorded
    with pytest.raises(KeyboardInterrupt):
        mixed(list(TASKS), env, tmp_path, 4)
    before = {t: _rows(tmp_path / t) for t in TASKS}
    assert sum(map(len, before.values())) > 0   # some worlds succeeded before the crash (goals 2-8 steps)
    for t in TASKS:   # the crash came in the first batch: every committed episode is staged, with its files
        assert readable_episodes(tmp_path / t) == 0 and not list((tmp_path / t / "data").rglob("*.parquet"))
        staged = sorted((tmp_path / t / ".staging").glob("episode_*"))
        assert len(staged) == len(before[t]) and all(len(list(d.glob("*.mp4"))) == 2 for d in staged)
    summaries = mixed(list(TASKS), FakeMixedEnv(TASKS, 6), tmp_path, 4)
    assert [s["episodes"] for s in summaries] == [4, 4, 4]
    for t in TASKS:
        assert LeRobotDataset(tmp_path / t).num_episodes == 4 and not (tmp_path / t / ".staging").exists()
        rows = _rows(tmp_path / t)
        assert rows[:len(before[t])] == before[t] and min(int(r["batch"]) for r in rows[len(before[t]):]) >= 1


@pytest.mark.parametrize("mixed", [False, True])
def test_training_collects_as_configured(tmp_path, monkeypatch, mixed):
    """data.collect: train.py's collection calls dem_jax.data.collect.collect (a function, not argv strings), mixed
    with num_worlds per task (all tasks in one batch) or one env per task."""
    from dem_jax.training.config_loader import load_config
    from dem_jax.training.data import generate_demos

    seen = []
    monkeypatch.setattr(collect, "collect", lambda tasks, out, **kw: seen.append((tasks, out, kw)) or [])
    config = load_config("dem.py:mid")
    config.data.dataset_dir = str(tmp_path)
    config.data.collect.mixed = mixed
    config.data.collect.preset = "ultrafast"
    generate_demos(config, list(TASKS))
    tasks, out, kw = seen[0]
    assert tasks == list(TASKS) and out == str(tmp_path) and kw["mixed"] == mixed
    assert kw["num_worlds"] == config.data.collect.num_worlds * (3 if mixed else 1)
    assert (kw["episodes"], kw["resolution"], kw["preset"]) == (50, 128, "ultrafast")
