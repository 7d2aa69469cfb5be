"""What a run survives: stop signals, typos with --overwrite, interrupted collections, damaged checkpoints, NaN."""
import json
import os
import signal
from pathlib import Path

import jax
import numpy as np
import pytest

from dem_jax.training import checkpointing, trainer
from dem_jax.training.config_check import ConfigError
from dem_jax.training.config_loader import load_config


def _config(*over):
    return load_config("dem.py:test", ["total_steps=6", "checkpoint.every=100", "log.every=0", *over])


@pytest.mark.parametrize("at", [1, 2, 3, 4, 5])
def test_a_stop_signal_at_any_step_saves_the_step_it_reports(tmp_path, monkeypatch, at):
    """SIGTERM while step `at` runs (inside the compiled step, the worst moment of the old double read): the run
    stops after that step and the checkpoint of exactly that step is on disk."""
    real = trainer.make_train_step

    def wrapped(*a, **k):
        step_fn = real(*a, **k)
        calls = []

        def fn(*args):
            out = step_fn(*args)
            calls.append(1)
            if len(calls) == at:
                os.kill(os.getpid(), signal.SIGTERM)
            return out
        return fn
    monkeypatch.setattr(trainer, "make_train_step", wrapped)
    summary = trainer.train(_config(), tmp_path)
    assert summary["stopped_by"] == "SIGTERM" and summary["end_step"] == at
    assert checkpointing.Checkpointer(tmp_path / "checkpoints", every=100).all_steps() == [at]


def test_overwrite_with_a_typo_deletes_nothing(tmp_path):
    trainer.train(_config("total_steps=2"), tmp_path)
    before = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    with pytest.raises(ConfigError, match=r"config.model.head='nosuch' is not one of .*meanflow"):
        trainer.train(_config("model.head=nosuch"), tmp_path, overwrite=True)
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == before
    assert (tmp_path / "metrics.jsonl").is_file()


def test_names_are_checked_before_anything_is_collected(tmp_path, monkeypatch):
    from dem_jax.training import data
    monkeypatch.setattr(data, "generate_demos", lambda *a: pytest.fail("collected before the name check"))
    cfg = load_config("dem.py:tiny", [f"data.dataset_dir='{tmp_path / 'none'}'", "model.vision='convnext_tset'"])
    with pytest.raises(ConfigError, match="did you mean 'convnext_test'"):
        trainer.train(cfg, tmp_path / "run")


def test_an_interrupted_collection_is_resumed_not_trained_on(tmp_path, monkeypatch):
    """A task dataset short of its quota (Ctrl-C during the first collection) is handed back to the resumable
    collector instead of failing as 'empty dataset' forever."""
    from dem_jax.training import data
    root = tmp_path / "demos"
    (root / "OpenDrawer" / "meta").mkdir(parents=True)
    (root / "OpenDrawer" / "meta" / "info.json").write_text("{}")  # what an interrupted first batch leaves
    calls = []

    def collect(config, tasks):  # stands in for the (resumable) collector
        calls.append(list(tasks))
        raise KeyboardInterrupt
    monkeypatch.setattr(data, "generate_demos", collect)
    cfg = load_config("dem.py:tiny", [f"data.dataset_dir='{root}'", "data.tasks=('OpenDrawer','TurnOnSinkFaucet')"])
    with pytest.raises(KeyboardInterrupt):
        data.make_data(cfg, 16)
    assert calls == [["OpenDrawer", "TurnOnSinkFaucet"]]
    assert data.recorded_episodes(root / "OpenDrawer") == 0


@pytest.mark.parametrize("fmt", ["v3.0", "v2.1"])
def test_an_interrupted_collection_resumes_in_its_format_and_completes(tmp_path, monkeypatch, fmt):
    """Ctrl-C after some committed episodes (v3.0: still staged, not yet flushed; v2.1: in episodes.jsonl): the
    trainer hands the task back to the collector (v3.0 counts only what readers see), whose re-run keeps the
    committed episodes, flushes and completes; then the data loads."""
    from dem_jax.data import DatasetWriter, kitchen_features, open_dataset
    from dem_jax.data.synthetic import synthetic_episode
    from dem_jax.training import data
    rng = np.random.default_rng(0)
    tiny_tasks = list(load_config("dem.py:tiny").data.tasks)
    for task in tiny_tasks:
        w = DatasetWriter(tmp_path / task, kitchen_features(32), dataset_format=fmt)
        for i in range(2):
            w.add_episode(synthetic_episode(rng, 5, 32), "open it", {"task_name": task, "batch": i})
        del w   # interrupted: no finalize
    counted = {t: data.recorded_episodes(tmp_path / t) for t in tiny_tasks}
    assert counted == dict.fromkeys(counted, 0 if fmt == "v3.0" else 2)
    calls = []

    def collect(config, tasks):   # the collector's resume: reopen (recover), add the missing episode, finalize
        calls.append(list(tasks))
        for t in tasks:
            w = DatasetWriter(tmp_path / t, kitchen_features(32))
            assert w.format == fmt and w.num_episodes == 2 and [r["batch"] for r in w.episodes] == [0, 1]
            w.add_episode(synthetic_episode(rng, 5, 32), "open it", {"task_name": t, "batch": 2})
            w.finalize()
    monkeypatch.setattr(data, "generate_demos", collect)
    cfg = load_config("dem.py:tiny", [f"data.dataset_dir={tmp_path}", "data.collect.episodes_per_task=3",
                                      "data.image_size=32"])
    source, stats, instructions, _ = data.make_data(cfg, 4)
    assert calls == [tiny_tasks]
    assert open_dataset(tmp_path / tiny_tasks[0]).num_episodes == 3 and "open it" in instructions
    assert next(iter(source))["images"].shape[0] == 4
    source.close()


def test_a_torn_last_line_of_the_v3_staging_journal_is_not_counted(tmp_path):
    from dem_jax.data import DatasetWriter, kitchen_features
    from dem_jax.data.synthetic import synthetic_episode
    w = DatasetWriter(tmp_path, kitchen_features(32))
    for _ in range(2):
        w.add_episode(synthetic_episode(np.random.default_rng(0), 4, 32), "t")
    journal = tmp_path / ".staging" / "episodes.jsonl"
    journal.write_text(journal.read_text()[:-20])   # the second line torn by a crash
    w2 = DatasetWriter(tmp_path, kitchen_features(32))
    assert w2.num_episodes == 1 and not (tmp_path / ".staging" / "episode_000001").exists()
    w2.finalize()
    from dem_jax.data import LeRobotDataset
    assert LeRobotDataset(tmp_path).num_episodes == 1


def _corrupt(step_dir: Path, offset: int = 200, n: int = 64):
    """Flip n bytes of the largest file of a checkpoint's params (the array data)."""
    f = max((p for p in (step_dir / "params").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    b = bytearray(f.read_bytes())
    for i in range(offset, min(len(b), offset + n)):
        b[i] ^= 0xFF
    f.write_bytes(bytes(b))


def test_a_damaged_newest_checkpoint_falls_back_and_is_reported(tmp_path, capsys):
    trainer.train(_config("checkpoint.every=3", "checkpoint.keep=3"), tmp_path)
    ck = tmp_path / "checkpoints"
    assert sorted(int(p.name) for p in ck.iterdir() if p.name.isdigit()) == [3, 6]
    _corrupt(ck / "6")
    params, stats, _ = checkpointing.restore_params(tmp_path)  # evaluation: the newest readable one
    assert "checkpoints/6 is damaged" in capsys.readouterr().err
    p3, _, _ = checkpointing.restore_params(tmp_path, step=3)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(p3)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(checkpointing.CheckpointError, match="checkpoints/6 is damaged"):
        checkpointing.restore_params(tmp_path, step=6)
    out = trainer.train(_config("checkpoint.every=3", "checkpoint.keep=3", "total_steps=9"), tmp_path)
    assert out["start_step"] == 3 and out["end_step"] == 9  # resumed from 3, step 6 moved aside
    assert (ck / "6.damaged").is_dir() and "checkpoint 6 is damaged" in capsys.readouterr().out


def test_a_damaged_optimizer_state_is_not_resumed_from(tmp_path, capsys):
    """The train state (optimizer moments, step, rng) carries a digest too: flipped bytes there make the resume
    fall back to the previous checkpoint instead of restoring garbage and failing with NaN steps later."""
    trainer.train(_config("checkpoint.every=3", "checkpoint.keep=3"), tmp_path)
    ck = tmp_path / "checkpoints"
    f = max((p for p in (ck / "6" / "train_state").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    b = bytearray(f.read_bytes())
    for i in range(200, min(len(b), 264)):
        b[i] ^= 0xFF
    f.write_bytes(bytes(b))
    out = trainer.train(_config("checkpoint.every=3", "checkpoint.keep=3", "total_steps=9"), tmp_path)
    assert out["start_step"] == 3 and out["end_step"] == 9
    assert "checkpoint 6 is damaged" in capsys.readouterr().out


def test_a_torn_last_line_of_episodes_jsonl_is_not_counted(tmp_path):
    from dem_jax.training.data import recorded_episodes
    meta = tmp_path / "meta"
    meta.mkdir()
    (meta / "episodes.jsonl").write_text('{"episode_index": 0, "length": 5}\n{"episode_index": 1, "len')
    assert recorded_episodes(tmp_path) == 1


def test_an_unknown_long_instruction_gives_a_short_message():
    from dem_jax.language import make_language_encoder
    enc = make_language_encoder("one_hot", task_names=["open the drawer", "turn on the faucet"])
    with pytest.raises(ValueError) as e:
        enc.tokenize(["x" * 10_000])
    assert len(str(e.value)) < 300 and "10000 characters" in str(e.value)


def test_non_finite_statistics_are_refused_at_save(tmp_path):
    ckpt = checkpointing.Checkpointer(tmp_path, every=1, keep=1, keep_best=0, async_save=False)
    bad = {"state": {"mean": [float("nan")], "std": [1.0]}, "action": {"mean": [0.0], "std": [1.0]}}
    with pytest.raises(checkpointing.CheckpointError, match="state.mean are not finite"):
        ckpt.save(1, {"w": np.ones(2)}, {}, jax.random.key(0), {}, {}, bad)
    ckpt.close()


def test_a_resume_with_another_architecture_is_one_line(tmp_path):
    trainer.train(_config("total_steps=2"), tmp_path)
    with pytest.raises(checkpointing.CheckpointError) as e:
        trainer.train(_config("total_steps=4", "model.head_dim=48"), tmp_path)
    msg = str(e.value)
    assert "another architecture" in msg and "saved [" in msg and "this config [" in msg and "\n" not in msg


def test_dataset_metadata_is_checked_naming_file_and_field(tmp_path):
    from dem_jax.data.errors import DatasetError
    from dem_jax.data.lerobot import LeRobotDataset
    root = tmp_path / "ds"
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "tasks.jsonl").write_text('{"task_index": 0, "task": "x"}\n')
    (root / "meta" / "episodes.jsonl").write_text('{"episode_index": 0, "length": 3}\n')
    feats = {"observation.state": {"dtype": "float32", "shape": [16]}, "action": {"dtype": "float32", "shape": [12]}}
    cases = [({"fps": 0}, "field 'fps'"), ({"fps": "fast"}, "field 'fps'"),
             ({"data_path": "../../etc/{episode_index}.parquet"}, "field 'data_path'"),
             ({"features": {**feats, "observation.images.cam": {"dtype": "video", "shape": [64, 64]}}},
              "field 'features.observation.images.cam.shape'")]
    for over, field in cases:
        info = {"fps": 20, "data_path": "data/{episode_index}.parquet", "features": feats, **over}
        (root / "meta" / "info.json").write_text(json.dumps(info))
        with pytest.raises(DatasetError, match=field) as e:
            LeRobotDataset(root)
        assert "info.json" in str(e.value)
    (root / "meta" / "info.json").write_text(json.dumps({"fps": 20, "data_path": "d/{episode_index}.pq",
                                                         "features": feats}))
    (root / "meta" / "stats.json").write_text(json.dumps({"action": {"mean": [float("nan")] * 12,
                                                                     "std": [1.0] * 12}}))
    with pytest.raises(DatasetError, match=r"stats.json: field 'action.mean'"):
        LeRobotDataset(root).stats()


def test_config_paths_resolve_to_shipped_configs_and_refuse_non_python(tmp_path, monkeypatch):
    from dem_jax.training.config_loader import REPO_ROOT, resolve_config_path
    monkeypatch.chdir(tmp_path)
    (tmp_path / "dem.py").write_text("raise SystemExit('the wrong dem.py')\n")
    assert resolve_config_path("dem.py")[0] == REPO_ROOT / "configs" / "dem.py"
    assert resolve_config_path("./dem.py")[0] == tmp_path / "dem.py"  # an explicit path is taken as it is
    (tmp_path / "passwd").write_text("root:x:0:0::/root:/bin/bash\n")
    with pytest.raises(ValueError, match="not a Python config file"):
        resolve_config_path(str(tmp_path / "passwd"))


def test_a_second_stop_signal_stops_at_once_with_its_own_exception(tmp_path, monkeypatch):
    """SIGTERM twice inside one step: the second one raises trainer.StopNow (train.py turns it into one line and
    exit 143) instead of a KeyboardInterrupt traceback; the checkpoint saved before stays."""
    trainer.train(_config("total_steps=2", "checkpoint.every=2"), tmp_path)
    real = trainer.make_train_step

    def wrapped(*a, **k):
        step_fn = real(*a, **k)

        def fn(*args):
            out = step_fn(*args)
            os.kill(os.getpid(), signal.SIGTERM)
            os.kill(os.getpid(), signal.SIGTERM)
            return out
        return fn
    monkeypatch.setattr(trainer, "make_train_step", wrapped)
    with pytest.raises(trainer.StopNow) as e:
        trainer.train(_config("total_steps=6", "checkpoint.every=2"), tmp_path)
    assert e.value.signum == signal.SIGTERM
    assert checkpointing.Checkpointer(tmp_path / "checkpoints", every=100).all_steps() == [2]
