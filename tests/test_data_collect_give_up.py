"""dem_jax.data.collect --give-up: a task whose expert keeps failing ends the collection with a clear error instead of
rolling out batches forever; the episodes kept before stay and a re-run resumes."""
import json

import jax
import numpy as np
import pytest
from test_data_collect import FakeEnv, collect_one, fake_act
from test_data_collect_mixed import TASKS, FakeMixedEnv, _patch_registry, mixed

import envs

from dem_jax.data import collect
from dem_jax.data import collect_loop as loop


def _state(root):
    return json.loads((root / "meta" / "collect.json").read_text())


def test_a_task_that_never_succeeds_gives_up_after_whole_batches(tmp_path):
    env = FakeEnv(goals=[50, 50, 50, 50])   # > horizon: never succeeds
    with pytest.raises(loop.GaveUp, match="OpenDrawer: none of its last 8 episodes"):
        collect_one("OpenDrawer", env, fake_act, tmp_path, episodes=3, resolution=16, progress=False,
                    give_up=7, max_batches=5)   # without the give-up: 5 batches, no error
    st = _state(tmp_path / "OpenDrawer")
    assert st["next_batch"] == 2 and st["worlds"] == 8 and st["episodes"] == 0   # two batches of 4 worlds


def test_a_kept_episode_resets_the_count(tmp_path):
    env = FakeEnv(goals=[50, 50, 3, 50])   # one success per batch: 3 failures, then a keep, and so on
    s = collect_one("OpenDrawer", env, fake_act, tmp_path, episodes=3, resolution=16, progress=False,
                    give_up=4, patience=0)
    assert s["episodes"] == 3 and s["worlds"] == 12
    with pytest.raises(loop.GaveUp):   # the default limit is reached at GIVE_UP failures in a row
        loop.check_give_up("OpenDrawer", loop.GIVE_UP, loop.GIVE_UP, 1000)
    loop.check_give_up("OpenDrawer", loop.GIVE_UP - 1, loop.GIVE_UP, 1000)
    loop.check_give_up("OpenDrawer", 10 ** 6, 0, 10 ** 6)   # 0: never


class MixedFailing(FakeMixedEnv):
    """FakeMixedEnv whose task 1 (CloseFridge) never succeeds."""

    def _state(self, info):
        out = super()._state(info)
        s = np.where(info["task_id"] == 1, False, out["metrics"]["success"])
        out.update(done=s, reward=s.astype(np.float32), metrics={"success": s})
        return out


def test_mixed_gives_up_on_the_failing_task_and_keeps_the_others_episodes(tmp_path):
    env = MixedFailing(list(TASKS), num_worlds=6)   # 2 worlds per task and batch
    with pytest.raises(loop.GaveUp, match="CloseFridge: none of its last 4 episodes"):
        mixed(list(TASKS), env, tmp_path, 10, give_up=3, max_batches=5)
    assert [_state(tmp_path / t)["episodes"] for t in TASKS] == [4, 0, 4]   # 2 batches x 2 worlds
    assert _state(tmp_path / "CloseFridge")["worlds"] == 4


def test_cli_exits_1_with_the_reason(tmp_path, monkeypatch, capsys):
    _patch_registry(monkeypatch, [])
    monkeypatch.setattr(envs, "make", lambda task, **kw: MixedFailing(task, kw["num_worlds"], kw["resolution"]),
                        raising=False)
    monkeypatch.setattr(jax, "jit", lambda f: f)
    assert collect.main(["--tasks", "all", "--out", str(tmp_path), "--episodes", "5", "--resolution", "16",
                         "--num-worlds", "6", "--give-up", "2", "--max-batches", "4"]) == 1
    assert "dem_jax.data.collect: CloseFridge: none of its last 2 episodes" in capsys.readouterr().err
