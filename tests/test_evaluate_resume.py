"""evaluate.py keeps each finished task's results (<out>/tasks/<Task>.json) and a re-run reuses them."""
import json

import jax
import jax.numpy as jnp
import pytest

import evaluate as cli
import dem_jax.evaluation as evaluation
from dem_jax.evaluation import runner
from dem_jax.evaluation.resume import load_done, params_fingerprint, save_task, task_file

TASKS = ["OpenDrawer", "TurnOnSinkFaucet"]


def _args(out, *extra):
    return ["--policy", "zero", "--tasks", ",".join(TASKS), "--episodes", "2", "--num-envs", "2",
            "--resolution", "16", "--max-steps", "2", "--videos", "0", "--no-time-policy", "--out", str(out),
            *extra]


def _entry(task, length=2.0):
    return runner._task_entry(task, [False, True], [2, 2], [7, 8], ["a", "b"], [None, None], [], 1.0, 0.5, 8, 2,
                              1, 8) | {
        "videos": [], "mean_length": length}


def test_load_done_matches_settings_exactly(tmp_path):
    settings = {"policy": "zero", "seed": 0, "max_steps": None}
    save_task(tmp_path, "OpenDrawer", _entry("OpenDrawer"), settings)
    save_task(tmp_path, "TurnOnSinkFaucet", _entry("TurnOnSinkFaucet"), {**settings, "seed": 1})
    task_file(tmp_path, "NavigateKitchen").write_text("{not json")
    save_task(tmp_path, "OpenCabinet", {**_entry("OpenCabinet"), "videos": [str(tmp_path / "gone.mp4")]}, settings)
    done, skipped = load_done(tmp_path, ["OpenDrawer", "TurnOnSinkFaucet", "NavigateKitchen", "OpenCabinet",
                                         "TurnOffStove"], settings)
    assert list(done) == ["OpenDrawer"] and done["OpenDrawer"]["successes"] == 1
    assert skipped["TurnOnSinkFaucet"] == "other settings (seed)"
    assert skipped["NavigateKitchen"].startswith("unreadable (JSONDecodeError")
    assert skipped["OpenCabinet"] == "its videos are missing" and "TurnOffStove" not in skipped


def test_evaluate_uses_done_entries_and_runs_nothing_for_them(capsys):
    done = {t: _entry(t, 100.0 + i) for i, t in enumerate(TASKS)}
    seen = []
    res = runner.evaluate("zero", tasks=TASKS[::-1], episodes=2, num_envs=2, resolution=16, done=done,
                          on_task=lambda t, e: seen.append(t), log=None, progress=True)
    assert "4/4" in capsys.readouterr().err  # the bar starts at the kept tasks' episodes
    assert list(res["tasks"]) == TASKS[::-1] and seen == []  # nothing was run, so nothing new to save
    assert res["tasks"]["OpenDrawer"]["mean_length"] == 100.0 and res["totals"]["world_steps"] == 16


def test_cli_passes_saved_tasks_and_saves_new_ones(tmp_path, monkeypatch, capsys):
    calls = []

    def fake_evaluate(policy, tasks, done, on_task, **kw):  # the runner's contract: on_task per task it runs
        calls.append(sorted(done))
        for t in tasks:
            if t not in done:
                on_task(t, _entry(t))
        return runner.evaluate(policy, tasks=tasks, done={t: done.get(t) or _entry(t) for t in tasks}, log=None,
                               **{k: kw[k] for k in ("episodes", "num_envs", "resolution")})
    monkeypatch.setattr(evaluation, "evaluate", fake_evaluate)
    assert cli.main(_args(tmp_path)) == 0 and calls[-1] == []
    assert all(task_file(tmp_path, t).exists() for t in TASKS)
    task_file(tmp_path, TASKS[1]).unlink()
    capsys.readouterr()
    assert cli.main(_args(tmp_path)) == 0 and calls[-1] == ["OpenDrawer"]
    assert f"[eval] OpenDrawer: kept from {task_file(tmp_path, 'OpenDrawer')}" in capsys.readouterr().out
    assert cli.main(_args(tmp_path, "--seed", "3")) == 0 and calls[-1] == []
    assert "OpenDrawer: not reusing" in capsys.readouterr().out
    assert cli.main(_args(tmp_path, "--seed", "3", "--overwrite")) == 0 and calls[-1] == []
    assert cli.main(_args(tmp_path, "--seed", "3")) == 0 and calls[-1] == TASKS
    # results from another kitchen model are not reused, and the report names the kitchen it ran on
    assert cli.main(_args(tmp_path)) == 0 and calls[-1] == []   # the files hold the --seed 3 results
    assert cli.main(_args(tmp_path)) == 0 and calls[-1] == TASKS
    assert json.loads(task_file(tmp_path, TASKS[0]).read_text())["settings"]["kitchen"] == runner.kitchen_fingerprint()
    monkeypatch.setattr(runner, "kitchen_fingerprint", lambda: "0123456789ab")
    capsys.readouterr()
    assert cli.main(_args(tmp_path)) == 0 and calls[-1] == []
    assert "OpenDrawer: not reusing" in capsys.readouterr().out
    saved = json.loads(task_file(tmp_path, TASKS[0]).read_text())["settings"]
    assert saved["kitchen"] == "0123456789ab"
    assert load_done(tmp_path, TASKS, {**saved, "kitchen": "ba9876543210"})[1][TASKS[0]] == "other settings (kitchen)"
    assert json.loads((tmp_path / "results.json").read_text())["config"]["kitchen"] == "0123456789ab"
    assert "kitchen=0123456789ab" in (tmp_path / "results.md").read_text()


@pytest.mark.slow
def test_real_run_crash_then_resume(tmp_path, monkeypatch, capsys):
    real = runner._log_entry

    def second_task_fails(log, label, task, entry):
        if task == TASKS[1]:
            raise RuntimeError("simulated crash")
        real(log, label, task, entry)
    monkeypatch.setattr(runner, "_log_entry", second_task_fails)
    with pytest.raises(RuntimeError, match="simulated crash"):
        cli.main(_args(tmp_path))
    first = json.loads(task_file(tmp_path, TASKS[0]).read_text())
    assert first["entry"]["episodes"] == 2 and not task_file(tmp_path, TASKS[1]).exists()
    monkeypatch.setattr(runner, "_log_entry", real)
    capsys.readouterr()
    assert cli.main(_args(tmp_path)) == 0
    assert f"{TASKS[0]}: kept from" in capsys.readouterr().out
    res = json.loads((tmp_path / "results.json").read_text())
    assert list(res["tasks"]) == TASKS and res["tasks"][TASKS[0]] == json.loads(json.dumps(first["entry"]))


def test_params_fingerprint():
    p = {"a": jnp.arange(6.0).reshape(2, 3), "b": {"c": jnp.ones(4, jnp.bfloat16)}}
    assert params_fingerprint(p) == params_fingerprint(jax.tree.map(lambda x: jnp.array(x, copy=True), p))
    assert params_fingerprint(None) is None
    assert params_fingerprint({**p, "a": p["a"].at[1, 2].add(1e-3)}) != params_fingerprint(p)
    assert params_fingerprint({**p, "a": p["a"].reshape(3, 2)}) != params_fingerprint(p)
    assert params_fingerprint({"a2": p["a"], "b": p["b"]}) != params_fingerprint(p)
