"""benchmarks/nav_trace.py and faucet_trace.py on the scripted expert: the per-step host-loop rollout
(dem_jax.evaluation.trace) and each tool's reading of it (nav: the target, where each episode ends, whether the
target was in view; faucet: the approach to the lever's contact point and its angle; the failure phase)."""
import json
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest

from dem_jax.evaluation.trace import rollout
from envs.tasks.navigate_kitchen import NAMES
from envs.tasks.turn_on_sink_faucet import ON_ANGLE


def test_rollout_needs_one_source():
    with pytest.raises(ValueError, match="exactly one"):
        rollout("NavigateKitchen", lambda ctx, d, info: d.qpos, episodes=1, max_steps=1)


def _run_expert(tool: str, max_steps: int, tmp_path, monkeypatch) -> dict:
    """``benchmarks/<tool>.py --expert`` on 3 episodes of ``max_steps``: its JSON report (it must exit 0)."""
    out = tmp_path / f"{tool}.json"
    monkeypatch.setattr(sys, "argv", [f"{tool}.py", "--expert", "--episodes", "3", "--max-steps", str(max_steps),
                                      "--json", str(out)])
    with pytest.raises(SystemExit) as e:
        runpy.run_path(str(Path(__file__).resolve().parents[1] / f"benchmarks/{tool}.py"), run_name="__main__")
    assert e.value.code == 0
    return json.loads(out.read_text())


def test_nav_trace_expert(tmp_path, monkeypatch):
    rep = _run_expert("nav_trace", 60, tmp_path, monkeypatch)
    assert rep["phases"]["success"] == 3, rep["episodes"]   # the expert solves NavigateKitchen in 12-50 steps
    pose, goal = np.asarray(rep["trace"]["pose"]), np.asarray(rep["trace"]["goal"])
    assert pose.shape[:2] == (3, 61) and goal.shape == (3, 3)   # base x, y (m), yaw (rad), ...
    for r in rep["episodes"]:
        assert r["ends_at"] == r["target"] != r["start"]   # it ends in front of the named fixture, not the first
        assert r["final_m"] < 0.2 < r["start_dist_m"] and r["base_mode_frac"] == 1.0
        assert isinstance(r["target_in_view_at_start"], bool)
        d = np.linalg.norm(pose[r["episode"], :r["steps"] + 1, :2] - goal[r["episode"], :2], axis=1)
        assert d[-1] == pytest.approx(r["final_m"], abs=1e-3)
    seen = np.asarray(rep["trace"]["fixture_in_view"])
    assert seen.shape == (3, 61, 5)
    for r in rep["episodes"]:   # parked in front of the target, facing the wall: it is in view, the far end is not
        at_end = seen[r["episode"], r["steps"]]
        assert at_end[NAMES.index(r["target"])] and at_end.sum() < 5, at_end


def test_faucet_trace_expert(tmp_path, monkeypatch):
    """The expert reaches the contact point, pushes from on the lever and turns it past 0.40 rad in every episode;
    the trace's geometry agrees with the rows (the closest xy approach is the contact-point error's minimum)."""
    rep = _run_expert("faucet_trace", 150, tmp_path, monkeypatch)
    assert rep["phases"]["success"] == 3, rep["episodes"]
    err, angle = np.asarray(rep["trace"]["err_mm"]), np.asarray(rep["trace"]["angle"])
    assert err.shape == (3, 150, 3) and angle.shape == (3, 150)
    for r in rep["episodes"]:
        i, n = r["episode"], r["steps"]
        assert r["steps_on_lever"] > 0 and r["closest_xy_mm"] < 30 < r["start_xy_mm"]
        assert r["base_moved_m"] < 0.01 and r["base_mode_frac"] == 0.0   # the expert's arm alone turns it
        assert ON_ANGLE < r["max_angle"] < np.pi and angle[i, n - 1] > ON_ANGLE   # the step that succeeded
        xy = np.linalg.norm(err[i, :n, :2], axis=1)
        assert xy.min() == pytest.approx(r["closest_xy_mm"], abs=0.2)

