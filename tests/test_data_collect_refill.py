"""envs.collect --mixed --refill (envs/refill.py, envs/recording.py): finished worlds start their next episode in
place, against the fake mixed env of test_data_collect_mixed and, for ``step_refill`` itself, the real env."""
import threading

import jax
import numpy as np
import pytest
from test_data_collect_mixed import TASKS, FakeMixedEnv, _patch_registry, _rows, _State, fake_act

from dem_jax.data import LeRobotDataset
from envs import collect, collect_mixed
from envs.refill import Refill


class RefillEnv(FakeMixedEnv):
    """FakeMixedEnv with ``step_refill``: a masked world restarts at step 0 with the given task and seed."""

    def __init__(self, *a, stop_after=None, stop=None, **kw):
        super().__init__(*a, **kw)
        self.refills, self.stop_after, self.stop = [], stop_after, stop

    def step_refill(self, state, action, mask, task_ids, seeds):
        nxt = self.step(state, action)
        mask = np.asarray(mask, bool)
        if self.stop_after is not None and self.calls >= self.stop_after:
            self.stop.set()
        if not mask.any():
            return nxt
        self.refills.append(np.flatnonzero(mask).tolist())
        info = {k: np.array(v) for k, v in nxt.info.items()}
        k = np.where(mask, np.asarray(task_ids), info["task_id"])
        seed = np.where(mask, np.asarray(seeds) % 1000, info["seed"])
        info.update(task_id=k, seed=seed, goal=np.where(mask, 2 + k + seed % 5, info["goal"]),
                    step=np.where(mask, 0, info["step"]))
        return _State(**self._state(info))


def _episodes(root):
    """Per episode of a dataset: (its state column 0: the task index, column 15: the env step)."""
    ds = LeRobotDataset(root)
    return [ds.read_lowdim(i, (collect.STATE_KEY,))[collect.STATE_KEY] for i in range(ds.num_episodes)]


def test_refill_fills_every_task_in_one_batch_with_whole_episodes(tmp_path):
    """4 worlds, 5 episodes for each of 3 tasks: ONE reset, the finished worlds refilled (moving between tasks),
    every episode recorded from its reset frame (step 0) to its success, one step per frame, in its task's
    dataset; (batch, world, refill) names each episode once, and a refilled one carries its layout seed."""
    env = RefillEnv(TASKS, num_worlds=4)
    summaries, timing = collect_mixed.collect_mixed(list(TASKS), env, fake_act, tmp_path, 5, 16, progress=False,
                                                    refill=True)
    assert [s["episodes"] for s in summaries] == [5, 5, 5] and set(timing) == {"sim_s", "record_s"}
    assert len(env.resets) == 1 and env.refills   # one batch, refilled in place
    assert sum(s["worlds"] for s in summaries) >= 15
    worlds_tasks = {}
    for k, task in enumerate(TASKS):
        rows = _rows(tmp_path / task)
        assert {r["task_name"] for r in rows} == {task} and {r["batch"] for r in rows} == {0}
        assert len({(r["world"], r.get("refill", 0)) for r in rows}) == 5
        assert all(("layout_seed" in r) == bool(r.get("refill", 0)) for r in rows)
        for r in rows:
            worlds_tasks.setdefault(r["world"], set()).add(task)
        for state in _episodes(tmp_path / task):
            assert np.all(state[:, 0] == k)                                  # its task's frames
            assert np.array_equal(state[:, 15], np.arange(len(state)))       # from the reset on, no step skipped
            assert 2 + k <= len(state) <= 6 + k                              # the fake's goal: 2 + k + seed mod 5
    assert any(len(t) > 1 for t in worlds_tasks.values())   # a world moved on to another task


def test_refill_is_deterministic_and_a_rerun_resumes_in_a_new_batch(tmp_path):
    """The same collection twice gives the same episodes; asking for more later starts batch 1."""
    for out in (tmp_path / "a", tmp_path / "b"):
        collect_mixed.collect_mixed(list(TASKS), RefillEnv(TASKS, 4), fake_act, out, 3, 16, progress=False,
                                    refill=True)
    for task in TASKS:
        assert _rows(tmp_path / "a" / task) == _rows(tmp_path / "b" / task)
    collect_mixed.collect_mixed(list(TASKS), RefillEnv(TASKS, 4), fake_act, tmp_path / "a", 5, 16, progress=False,
                                refill=True)
    for task in TASKS:
        rows = _rows(tmp_path / "a" / task)
        assert len(rows) == 5 and [r["batch"] for r in rows[3:]] == [1, 1]


def test_stop_starts_no_new_episode_and_the_running_ones_end(tmp_path):
    """A stop (--max-minutes) mid-batch: no world is refilled after it, the episodes running then still end
    (committed), and the summaries come back short of the quota."""
    stop = threading.Event()
    env = RefillEnv(TASKS, num_worlds=4, stop_after=5, stop=stop)
    summaries, _ = collect_mixed.collect_mixed(list(TASKS), env, fake_act, tmp_path, 50, 16, progress=False,
                                               stop=stop, refill=True)
    got = sum(s["episodes"] for s in summaries)
    assert 4 <= got < 150 and len(env.resets) == 1
    assert env.calls <= 5 + 2 + 6 + 2   # after the stop: at most one planned refill, then the longest goal (6 + 2)


def test_assign_gives_idle_worlds_to_the_tasks_most_short():
    rng = np.random.default_rng(0)
    r = Refill({"a": 0, "b": 1}, min_idle=0.5)
    assert r.assign(np.array([3]), 8, {"a": 5, "b": 2}, rng) == []            # 1 idle of 8 < half, 7 still short
    got = r.assign(np.array([0, 2, 5, 6]), 8, {"a": 3, "b": 2, "c": 0}, rng)
    assert [(w, t) for w, t, _ in got] == [(0, "a"), (2, "a"), (5, "b"), (6, "a")]
    assert all(0 <= s < 2 ** 30 for *_, s in got)
    assert [w for w, *_ in r.assign(np.array([1, 4]), 8, {"a": 1}, rng)] == [1]   # all still short: no threshold
    stop = threading.Event()
    stop.set()
    assert Refill({"a": 0}, stop).assign(np.arange(8), 8, {"a": 4}, rng) == []
    assert Refill.limit(10, {"a": 9, "b": 8}, 4) == 10 * (1 + 5)
    with pytest.raises(ValueError, match="min_idle"):
        Refill({"a": 0}, min_idle=2.0)


def test_cli_refill_needs_mixed(tmp_path, monkeypatch, capsys):
    made = []
    _patch_registry(monkeypatch, made)
    with pytest.raises(SystemExit):
        collect.main(["--tasks", "all", "--out", str(tmp_path), "--refill"])
    assert "--refill refills a mixed batch" in capsys.readouterr().err


@pytest.mark.slow   # ~130 s on 2 CPU cores with a cold compilation cache (two reset / step programs)
def test_step_refill_resets_the_masked_worlds_and_steps_the_others():
    """The real env: step_refill's masked world equals a reset with its task id and layout seed (data, obs,
    info), the other world equals a plain step; with no world masked it is the plain step."""
    import envs
    env = envs.make(["OpenDrawer", "CloseFridge"], num_worlds=2, resolution=8, render=False)
    i32 = jax.numpy.int32
    s = env.reset(jax.random.PRNGKey(3), task_ids=jax.numpy.array([0, 1], i32), seeds=jax.numpy.array([5, 6], i32))
    a = jax.numpy.zeros((2, 12))
    stepped = env.step(s, a)
    got = env.step_refill(s, a, np.array([True, False]), np.array([1, 0], np.int32), np.array([77, 0], np.int32))
    ref = env.reset(jax.random.PRNGKey(0), task_ids=jax.numpy.array([1, 1], i32), seeds=jax.numpy.array([77, 77], i32))
    same = env.step_refill(s, a, np.zeros(2, bool), np.zeros(2, np.int32), np.zeros(2, np.int32))

    def world(x, i):
        return jax.tree.map(lambda v: np.asarray(v)[i], (x.data.qpos, x.data.xpos, x.obs, x.info, x.metrics, x.done))
    for mine, want in ((world(got, 0), world(ref, 0)), (world(got, 1), world(stepped, 1)),
                       (world(same, 0), world(stepped, 0)), (world(same, 1), world(stepped, 1))):
        jax.tree.map(lambda u, v: np.testing.assert_allclose(u, v, rtol=1e-5, atol=1e-5), mine, want)
    assert int(got.info["step"][0]) == 0 and int(got.info["step"][1]) == 1
    with pytest.raises(ValueError, match="mask must have shape"):
        env.step_refill(s, a, np.zeros(3, bool), np.zeros(2, np.int32), np.zeros(2, np.int32))
