"""Every command-line tool rejects bad numbers and task names with one usage line (exit 2), before any work."""
from __future__ import annotations

import argparse
import importlib

import pytest

from envs.argtypes import float_at_least, int_at_least, int_list, task_names

BAD = [  # (module, argv, text the usage error must contain)
    ("envs.bench", ["--worlds", "0"], "argument --worlds: must be >= 1, got 0"),
    ("envs.bench", ["--steps", "-1"], "argument --steps: must be >= 1, got -1"),
    ("envs.bench", ["--resolution", "4"], "argument --resolution: must be >= 8, got 4"),
    ("envs.bench", ["--task", "Nope"], "unknown or unimplemented tasks ['Nope']"),
    ("envs.view", ["--task", "PickPlaceToasterOven", "--out", "x.mp4"],
     "unknown or unimplemented tasks ['PickPlaceToasterOven']"),
    ("envs.view", ["--grid", "g.png", "--resolution", "0"], "argument --resolution: must be >= 8, got 0"),
    ("envs.expert_eval", ["--batch", "0"], "argument --batch: must be >= 1, got 0"),
    ("envs.expert_eval", ["--seeds", "20", "--batch", "16"], "--seeds 20 must be a multiple of --batch 16"),
    ("envs.expert_eval", ["--tasks", "OpenDrawer,Nope"], "unknown or unimplemented tasks ['Nope']"),
    ("dem_jax.data.collect", ["--episodes", "0"], "argument --episodes: must be >= 1, got 0"),
    ("dem_jax.data.collect", ["--num-worlds", "x"], "argument --num-worlds: must be an integer, got 'x'"),
    ("dem_jax.data.collect", ["--crf", "52"], "argument --crf: must be in [0, 51], got 52"),
    ("dem_jax.data.collect", ["--patience", "-1"], "argument --patience: must be a finite number >= 0.0, got -1"),
    ("dem_jax.data.collect", ["--encode-threads", "-1"], "argument --encode-threads: must be >= 0, got -1"),
    ("dem_jax.data.collect", ["--tasks", "Nope", "--out", "unused"], "unknown or unimplemented tasks ['Nope']"),
    ("dem_jax.bench.latency", ["latency", "--batch", "8,0"], "argument --batch: must be >= 1, got 0"),
    ("dem_jax.bench.latency", ["latency", "--batch", ","], "argument --batch: must be a comma-separated list"),
    ("dem_jax.bench.latency", ["latency", "--iters", "0"], "argument --iters: must be >= 1, got 0"),
    ("dem_jax.bench.profiling", ["--out", "p", "--calls", "0"], "argument --calls: must be >= 1, got 0"),
    ("dem_jax.bench.training", ["--config", "dem.py:tiny", "--steps", "0"], "argument --steps: must be >= 1"),
    ("dem_jax.bench.data", ["--epochs", "0"], "argument --epochs: must be a finite number > 0.0, got 0"),
    ("dem_jax.bench.data", ["--workers", "2", "0"], "argument --workers: must be >= 1, got 0"),
    ("evaluate", ["--policy", "zero", "--videos", "-1"], "argument --videos: must be >= 0, got -1"),
    ("evaluate", ["--policy", "zero", "--episodes", "0"], "argument --episodes: must be >= 1, got 0"),
    ("dem_jax.bench.evaluation", ["--num-envs", "0"], "argument --num-envs: must be >= 1, got 0"),
    ("dem_jax.bench.evaluation", ["--tasks", "Nope", "--policy", "zero"], "unknown or unimplemented tasks"),
]


@pytest.mark.parametrize("module,argv,message", BAD, ids=[f"{m}:{' '.join(a)}" for m, a, _ in BAD])
def test_bad_arguments_are_one_usage_line(module, argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    main = importlib.import_module(module).main
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert "Traceback" not in err
    assert list(tmp_path.iterdir()) == []  # nothing was written


def test_argtypes_parse_and_reject():
    assert int_at_least(1)("3") == 3 and int_at_least(0, 51)("51") == 51
    assert int_list(1)(" 8, 32,128 ") == (8, 32, 128)
    assert float_at_least(0.0)("0") == 0.0 and float_at_least(0.0, strict=True)("0.5") == 0.5
    for parse, text in [(int_at_least(1), "0"), (int_at_least(1), "1.5"), (int_at_least(0, 51), "52"),
                        (int_list(1), ""), (int_list(1), "8,x"), (float_at_least(0.0), "nan"),
                        (float_at_least(0.0), "inf"), (float_at_least(0.0, strict=True), "0")]:
        with pytest.raises(argparse.ArgumentTypeError):
            parse(text)


def test_task_names():
    known = ["OpenDrawer", "TurnOffStove", "NavigateKitchen"]
    assert task_names("all", known) == known
    assert task_names(" OpenDrawer , TurnOffStove ", known) == ["OpenDrawer", "TurnOffStove"]
    assert task_names(["NavigateKitchen"], known) == ["NavigateKitchen"]
    with pytest.raises(ValueError, match="no tasks given"):
        task_names(" , ", known)
    with pytest.raises(ValueError, match=r"unknown or unimplemented tasks \['CloseFridge', 'Nope'\]"):
        task_names("OpenDrawer,CloseFridge,Nope", known)


def test_evaluation_bench_reports_a_policy_it_cannot_build_in_one_line(tmp_path, monkeypatch):
    """The default tiny policy rejects a resolution off its stride: one line naming the tool, no traceback."""
    monkeypatch.chdir(tmp_path)
    from dem_jax.bench.evaluation import main
    with pytest.raises(SystemExit) as e:
        main(["--resolution", "24", "--repeats", "1", "--episodes", "1", "--num-envs", "1"])
    assert isinstance(e.value.code, str), e.value.code
    assert e.value.code.startswith("python -m dem_jax.bench.evaluation: image_size 24 is not a multiple"), e.value.code
    assert list(tmp_path.iterdir()) == []
