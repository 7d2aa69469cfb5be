"""dem_jax.data.collect --max-minutes: a run that ends on time finishes its batches in flight and prints its summaries."""
import json

import pytest
from test_data_collect import FakeEnv, _episodes, _fake_registry
from test_data_collect_mixed import TASKS, FakeMixedEnv, _patch_registry, _rows

import envs

from dem_jax.data import collect


class FakeTimer:
    """threading.Timer stand-in that never fires by itself: :meth:`fire_at_step` runs the last started one's
    callback at a chosen env step (so the test, not the clock, says when the time is up)."""
    started = []

    def __init__(self, seconds, fn):
        self.seconds, self.fn, self.daemon = seconds, fn, False

    def start(self):
        FakeTimer.started.append(self)

    def cancel(self):
        pass

    @classmethod
    def fire_at_step(cls, monkeypatch, env_cls, k):
        """Patch ``env_cls.step`` so that its k-th call (over all envs) fires the timer first."""
        calls, step = [0], env_cls.step

        def stepped(self, state, action):
            calls[0] += 1
            if calls[0] == k:
                cls.started[-1].fn()
            return step(self, state, action)
        monkeypatch.setattr(env_cls, "step", stepped)


def test_max_minutes_ends_after_the_batch_in_flight(tmp_path, monkeypatch, capsys):
    """--max-minutes: once it passes, the batch in flight finishes, no task starts another batch (nor a first
    one: its env is not built), the summaries print, and a re-run resumes."""
    builds = []
    _fake_registry(monkeypatch)
    make = envs.make
    monkeypatch.setattr(envs, "make", lambda task, **kw: builds.append((task,)) or make(task, **kw), raising=False)
    monkeypatch.setattr(collect.threading, "Timer", FakeTimer)
    FakeTimer.fire_at_step(monkeypatch, FakeEnv, 3)
    args = ["--tasks", "all", "--episodes", "50", "--resolution", "16", "--num-worlds", "4", "--out", str(tmp_path), "--per-task"]
    assert collect.main(args + ["--max-minutes", "0.5"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    assert FakeTimer.started[-1].seconds == 30 and FakeTimer.started[-1].daemon
    assert [b[0] for b in builds] == ["OpenDrawer"] and lines[0]["task"] == "OpenDrawer"
    first = lines[0]["episodes"]
    assert 0 < first <= 4 and len(lines) == 2 and lines[-1]["stopped_by_time"] is True
    assert len({r["batch"] for r in _episodes(tmp_path / "OpenDrawer")}) == 1   # batch 0 only, complete
    with pytest.raises(SystemExit):
        collect.parse_args(args + ["--max-minutes", "0"])
    assert collect.main(args[:3] + ["2"] + args[4:]) == 0   # no limit: resumes, every task reaches 2
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    assert [x["episodes"] for x in lines[:3]] == [max(first, 2), 2, 2] and lines[-1]["stopped_by_time"] is False


def test_max_minutes_ends_a_mixed_collection_after_its_batch_in_flight(tmp_path, monkeypatch, capsys):
    """The mixed form with --max-minutes: the one env's batch in flight finishes (its episodes kept), no second batch starts."""
    made = []
    _patch_registry(monkeypatch, made)
    monkeypatch.setattr(collect.threading, "Timer", FakeTimer)
    FakeTimer.fire_at_step(monkeypatch, FakeMixedEnv, 3)
    assert collect.main(["--tasks", "all", "--out", str(tmp_path), "--resolution", "16", "--num-worlds", "6",
                         "--episodes", "50", "--max-minutes", "2"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    assert len(made[0].resets) == 1 and lines[-1]["stopped_by_time"] is True and len(lines) == 4
    assert sum(x["new_episodes"] for x in lines[:3]) == lines[-1]["new_episodes"] == 6   # goals <= horizon
    assert all(int(r["batch"]) == 0 for t in TASKS for r in _rows(tmp_path / t))
