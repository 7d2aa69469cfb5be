"""curves.png: metrics.jsonl drawn after each checkpoint and at the end of a run, and on demand."""
import json

import imageio.v2 as imageio
import numpy as np
import pytest

from dem_jax.training import NonFiniteError, curves, load_config, synthetic_data, train


def _cfg(*overrides):
    return load_config("dem.py:test", ["total_steps=6", "checkpoint.every=3", "log.curves=True", *overrides])


def _count_draws(monkeypatch):
    calls = []
    original = curves.write_curves

    def counted(workdir, out=None):
        calls.append(max(curves.read_metrics(workdir / "metrics.jsonl")[0]))  # the last step drawn
        return original(workdir, out)
    monkeypatch.setattr(curves, "write_curves", counted)
    return calls


def test_drawn_after_each_checkpoint_and_at_the_end(tmp_path, monkeypatch):
    calls = _count_draws(monkeypatch)
    train(_cfg(), tmp_path)
    assert calls == [3, 6]  # after the checkpoints of steps 3 and 6; nothing new logged by the end
    png = imageio.imread(tmp_path / "curves.png")
    assert png.ndim == 3 and png.std() > 0
    train(_cfg("total_steps=8", "checkpoint.every=100"), tmp_path)  # resumed to 8: drawn at its end
    assert calls == [3, 6, 8]


def test_drawn_when_the_loss_turns_non_finite(tmp_path, monkeypatch):
    calls = _count_draws(monkeypatch)
    orig = synthetic_data.SyntheticSource.__next__

    def poisoned(self):
        i = self.position
        b = orig(self)
        if i == 4:
            b["state"] = b["state"] * np.nan
        return b
    monkeypatch.setattr(synthetic_data.SyntheticSource, "__next__", poisoned)
    with pytest.raises(NonFiniteError):
        train(_cfg("checkpoint.every=100"), tmp_path)
    assert calls == [4] and (tmp_path / "curves.png").is_file()  # the steps before the bad one


def test_a_drawing_failure_is_a_warning(tmp_path, monkeypatch, capsys):
    def broken(workdir, out=None):
        raise RuntimeError("no fonts")
    monkeypatch.setattr(curves, "write_curves", broken)
    out = train(_cfg(), tmp_path)
    assert out["end_step"] == 6
    printed = capsys.readouterr().out  # the progress bar's channel
    assert printed.count("could not draw curves.png: RuntimeError: no fonts (not tried again this run)") == 1


def test_read_metrics_keeps_the_last_record_per_step_and_skips_a_cut_line(tmp_path):
    lines = [{"step": 1, "loss": 3.0}, {"step": 2, "loss": 2.0, "grad_norm": 1.0}, {"step": 2, "loss": 1.5},
             {"step": 2, "eval": True, "success/average": 0.25, "success/OpenDrawer": 0.5}]
    text = "\n".join(json.dumps(x) for x in lines) + '\n{"step": 3, "lo'
    (tmp_path / "metrics.jsonl").write_text(text)
    train_rows, eval_rows = curves.read_metrics(tmp_path / "metrics.jsonl")
    assert train_rows == {1: {"step": 1, "loss": 3.0}, 2: {"step": 2, "loss": 1.5}}
    assert list(eval_rows) == [2]
    fig = curves.curves_figure(train_rows, eval_rows)
    titles = [ax.get_title() for ax in fig.axes if ax.get_visible()]
    assert titles == ["loss", "closed-loop success (%)"]  # grad_norm was logged only in the replaced record
    success = fig.axes[1].get_lines()
    assert sorted(line.get_label() for line in success) == ["OpenDrawer", "average"]
    assert [list(line.get_ydata()) for line in success if line.get_label() == "average"] == [[25.0]]
    with pytest.raises(ValueError, match="no metrics"):
        curves.curves_figure({}, {})


def test_ema():
    assert curves.ema([1.0, 3.0, float("nan"), 3.0], span=3) == [1.0, 2.0, 2.0, 2.5]


def test_cli(tmp_path, capsys):
    with pytest.raises(SystemExit, match="does not exist"):
        curves.main([str(tmp_path)])
    (tmp_path / "metrics.jsonl").write_text(json.dumps({"step": 5, "loss": 1.0}) + "\n")
    assert curves.main([str(tmp_path), "--out", str(tmp_path / "c.png")]) == 0
    assert imageio.imread(tmp_path / "c.png").std() > 0


def test_train_py_names_the_picture(tmp_path):
    import subprocess
    import sys
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, str(root / "train.py"), "--config", "dem.py:test", "--workdir",
                        str(tmp_path), "--config.total_steps=2", "--config.log.curves=True"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"; curves {tmp_path / 'curves.png'}" in r.stdout and (tmp_path / "curves.png").is_file()
