"""Config resolution, variants, overrides, unknown-key and out-of-range errors and the ablation configs."""
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from dem_jax.training.config_check import ConfigError, check_config
from dem_jax.training.config_loader import (ConfigKeyError, REPO_ROOT, load_config, prepare_argv,
                                            resolve_config_path)

ABLATIONS = sorted(p.stem for p in (REPO_ROOT / "configs" / "ablations").glob("*.py") if not p.stem.startswith("_"))


def test_bare_name_path_and_variant_resolve():
    p, arg = resolve_config_path("dem.py:tiny")
    assert p == REPO_ROOT / "configs" / "dem.py" and arg == "tiny"
    assert resolve_config_path(str(REPO_ROOT / "configs" / "dem.py"))[0] == p
    assert resolve_config_path("head_act.py")[0].name == "head_act.py"
    assert resolve_config_path("ablations/head_act.py")[0].parent.name == "ablations"
    with pytest.raises(FileNotFoundError, match="dem.py"):
        resolve_config_path("dme.py")


def test_paper_recipe_and_tiny_variant():
    c = load_config("dem.py")
    assert (c.optim.head_lr, c.optim.vision_lr, c.optim.weight_decay) == (1e-4, 5e-5, 1e-4)
    assert (c.optim.b1, c.optim.b2, c.optim.eps, c.optim.grad_clip) == (0.9, 0.95, 1e-8, 1.0)
    assert (c.model.dispersive_weight, c.model.ratio_r_eq_t, c.data.chunk, c.total_steps) == (0.25, 0.5, 16, 300_000)
    assert (c.model.head_size, c.model.language, c.model.freeze_vision) == ("new100m", "neobert", False)
    t = load_config("dem.py:tiny")
    assert t.data.image_size == 64 and t.model.language == "minilm" and t.data.generate_if_missing
    with pytest.raises(ValueError, match="variant"):
        load_config("dem.py:nope")


def test_overrides_and_nearest_key_error():
    c = load_config("dem.py:test", ["optim.head_lr=3e-3", "data.tasks=('A','B')", "model.vision=convnext_test"])
    assert c.optim.head_lr == 3e-3 and tuple(c.data.tasks) == ("A", "B")
    with pytest.raises(ConfigKeyError, match=r"optim\.head_lr"):
        load_config("dem.py", ["optim.head_lrr=1"])
    with pytest.raises(ConfigKeyError, match=r"model\.dispersive_weight"):
        prepare_argv(["train.py", "--config", "dem.py", "--config.model.dispersive_wieght=0.1"])
    argv = prepare_argv(["train.py", "--config=dem.py:tiny", "--config.batch_size=8"])
    assert argv[1] == f"--config={REPO_ROOT / 'configs' / 'dem.py'}:tiny"


def test_cli_unknown_key_is_a_clean_error():
    r = subprocess.run([sys.executable, str(REPO_ROOT / "train.py"), "--config", "dem.py:test",
                        "--config.optim.grad_clp=2"], capture_output=True, text=True, cwd=REPO_ROOT, timeout=120)
    assert r.returncode != 0
    assert "optim.grad_clip" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("name", ABLATIONS)
def test_every_ablation_row_loads(name):
    full = load_config(f"ablations/{name}.py")
    tiny = load_config(f"ablations/{name}.py:tiny")
    assert tiny.data.image_size == 64
    if name.startswith("chunk_"):
        h = int(name.split("_")[1])
        assert full.data.chunk == h and full.model.replan_every == max(1, h // 2)
    if name.startswith("head_"):
        assert full.model.head == name[len("head_"):].replace("meanflow", "meanflow")
        assert full.model.num_sample_steps == {"meanflow": 1, "flow_matching": 10, "diffusion": 16, "act": 1}[
            full.model.head]
    assert '"""' in (REPO_ROOT / "configs" / "ablations" / f"{name}.py").read_text().split("\n")[0]
    assert f"--config ablations/{name}.py" in (REPO_ROOT / "configs" / "ablations" / f"{name}.py").read_text()


def test_ablation_set_covers_the_paper_tables():
    expected = {"vision_convnext_b_frozen", "vision_convnext_b_finetuned", "vision_vit_b16", "lang_none",
                "lang_one_hot", "lang_minilm", "lang_neobert_frozen", "lang_neobert_finetuned", "head_meanflow",
                "head_flow_matching", "head_diffusion", "head_act", "chunk_16", "chunk_8", "chunk_4", "chunk_2",
                "chunk_1"}
    assert expected <= set(ABLATIONS)


def test_every_dem_config_field_is_commented():
    """Every field of the base tree (dem_jax/config.py, which configs/dem.py starts from) carries a comment."""
    src = (REPO_ROOT / "dem_jax" / "config.py").read_text()
    body = src.split("def base_config")[1].split("\n    return c")[0]
    fields = [ln for ln in body.splitlines() if re.match(r"\s+c\.[\w.]+ = (?!ml_collections)", ln)]
    assert len(fields) > 40
    uncommented = [ln for ln in fields if "#" not in ln]
    # a field may instead be documented by the comment line(s) right above it
    lines = body.splitlines()
    uncommented = [ln for ln in uncommented if not lines[lines.index(ln) - 1].strip().startswith("#")]
    assert not uncommented, uncommented


@pytest.mark.parametrize("spec", ["dem.py", "dem.py:tiny", "dem.py:test", "dem.py:synthetic", "dem.py:mid"]
                         + [f"ablations/{n}.py" for n in ABLATIONS])
def test_every_shipped_config_passes_the_range_checks(spec):
    check_config(load_config(spec))


def test_mid_config_trains_on_every_implemented_task():
    import envs
    assert sorted(load_config("dem.py:mid").data.tasks) == sorted(envs.TASKS)


def test_range_checks_name_every_bad_field():
    with pytest.raises(ConfigError) as e:
        check_config(load_config("dem.py:test", ["batch_size=0", "optim.b2=1.0", "model.dispersive_tau=0.0",
                                                 "model.replan_every=9", "data.chunk=4"]))
    msg = str(e.value)
    for part in ["config.batch_size=0 must be >= 1", "config.optim.b2=1.0 must be in [0, 1)",
                 "config.model.dispersive_tau=0.0 must be > 0", "config.model.replan_every=9 must be <= "
                 "config.data.chunk=4"]:
        assert part in msg, msg
    import ml_collections
    check_config(ml_collections.ConfigDict({"model": {"vision_out_stage": "final"}}))  # a word it also takes
    with pytest.raises(ConfigError, match=r"vision_out_stage='last' must be a finite number or one of \['final'\]"):
        check_config(ml_collections.ConfigDict({"model": {"vision_out_stage": "last"}}))
    # stage 5 exists in EfficientNet-Lite0 (7 stages), not in a ConvNeXt (4)
    check_config(load_config("dem.py:tiny_effnet"))
    assert load_config("dem.py:tiny_effnet").model.vision_out_stage == 5
    with pytest.raises(ConfigError, match=r"vision_out_stage=5 must be in \[1, 4\] for convnext_test"):
        check_config(load_config("dem.py:tiny", ["model.vision_out_stage=5"]))


def test_bad_config_touches_nothing_and_builder_errors_are_config_errors(tmp_path):
    from dem_jax.training.trainer import setup, train
    (tmp_path / "checkpoints" / "3").mkdir(parents=True)
    (tmp_path / "metrics.jsonl").write_text("{}\n")
    with pytest.raises(ConfigError, match="config.total_steps=0"):
        train(load_config("dem.py:test", ["total_steps=0"]), tmp_path, overwrite=True)
    assert (tmp_path / "checkpoints" / "3").is_dir() and (tmp_path / "metrics.jsonl").exists()
    with pytest.raises(ConfigError, match=r"config.model.head='foo' is not one of \['meanflow'"):
        setup(load_config("dem.py:test", ["model.head=foo"]))


@pytest.mark.parametrize("args,message", [
    (["--config.optim.head_lr=-1"], "train.py: config.optim.head_lr=-1.0 must be >= 0"),
    (["--config.model.head=foo"], "train.py: config.model.head='foo' is not one of ['meanflow'"),
    (["--stop_after=0"], "train.py: --stop_after must be >= 1, got 0"),
])
def test_cli_bad_value_is_one_line(args, message, tmp_path):
    r = subprocess.run([sys.executable, str(REPO_ROOT / "train.py"), "--config", "dem.py:test",
                        "--workdir", str(tmp_path / "w"), *args], capture_output=True, text=True, cwd=REPO_ROOT,
                       timeout=300)
    assert r.returncode == 1, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith(message), r.stderr
    assert "Traceback" not in r.stderr


def test_cli_traceback_on_request(tmp_path):
    r = subprocess.run([sys.executable, str(REPO_ROOT / "train.py"), "--config", "dem.py:test", "--workdir",
                        str(tmp_path / "w"), "--config.model.head=foo"], capture_output=True, text=True,
                       cwd=REPO_ROOT, timeout=300, env={**os.environ, "DEM_JAX_TRACEBACK": "1"})
    assert r.returncode == 1 and "Traceback" in r.stderr and "config.model.head='foo' is not one of" in r.stderr
