"""Checkpoint I/O: local dirs, the HF cache layout, strict errors, prefixes, layout conversions, round trips."""
import json

import jax
import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from dem_jax.checkpoints import hf
from dem_jax.language import NeoBERTConfig, neobert_rules, neobert_shapes
from dem_jax.vision import build_vision


@pytest.fixture
def convnext_dir(tmp_path):
    spec = build_vision("convnext_test", 32)
    params = spec.init(jax.random.PRNGKey(0))
    spec.export(params, tmp_path / "ckpt")
    return spec, params, tmp_path / "ckpt"


def _rewrite(path, fn):
    t = load_file(str(path / "model.safetensors"))
    save_file(fn(dict(t)), str(path / "model.safetensors"))


def test_renamed_key_lists_missing_and_unexpected(convnext_dir):
    spec, _, d = convnext_dir
    def rename(t):
        t["stages.1.layers.0.gamma_renamed"] = t.pop("stages.1.layers.0.gamma")
        return t
    _rewrite(d, rename)
    with pytest.raises(hf.CheckpointError) as e:
        spec.load(d)
    msg = str(e.value)
    assert "missing keys (1): stages.1.layers.0.gamma" in msg
    assert "unexpected keys (1): stages.1.layers.0.gamma_renamed" in msg
    assert "shape" not in msg


def test_extra_key_is_unexpected(convnext_dir):
    spec, _, d = convnext_dir
    _rewrite(d, lambda t: t | {"head.weight": np.zeros((3, 3), np.float32)})
    with pytest.raises(hf.CheckpointError, match=r"unexpected keys \(1\): head.weight") as e:
        spec.load(d)
    assert "missing" not in str(e.value)


def test_wrong_shape_is_reported(convnext_dir):
    spec, _, d = convnext_dir
    _rewrite(d, lambda t: t | {"stages.2.layers.1.pointwise_conv1.weight": np.zeros((5, 64), np.float32)})
    with pytest.raises(hf.CheckpointError,
                       match=r"shape mismatches \(1\): stages.2.layers.1.pointwise_conv1.weight: "
                             r"checkpoint \(5, 64\) != expected \(256, 64\)"):
        spec.load(d)


def test_all_problems_listed_together(convnext_dir):
    spec, _, d = convnext_dir
    def break_all(t):
        t.pop("layer_norm.bias")
        t["extra"] = np.zeros(1, np.float32)
        t["stages.0.layers.0.gamma"] = np.zeros(3, np.float32)
        return t
    _rewrite(d, break_all)
    with pytest.raises(hf.CheckpointError) as e:
        spec.load(d)
    assert all(s in str(e.value) for s in ("missing keys (1)", "unexpected keys (1)", "shape mismatches (1)"))


def test_round_trip_and_model_prefix(convnext_dir, tmp_path):
    spec, params, d = convnext_dir
    back = spec.load(d)
    assert jax.tree.all(jax.tree.map(lambda a, b: np.array_equal(np.asarray(a), b), params, back))
    t = hf.read_safetensors_dir(d)
    prefixed = {("model." + k if k.startswith("stages") else k): v for k, v in t.items()}  # transformers' memory layout
    back2 = spec.from_tensors(prefixed)
    assert jax.tree.all(jax.tree.map(lambda a, b: np.array_equal(a, b), back, back2))
    dem = {"vision.model." + k: v for k, v in t.items()}  # DEM checkpoint prefix
    assert jax.tree.all(jax.tree.map(np.array_equal, back, spec.from_tensors(dem)))
    with pytest.raises(hf.CheckpointError, match="collides"):
        spec.from_tensors(t | {"model.layer_norm.bias": t["layer_norm.bias"]})


def test_config_mismatch_is_refused(convnext_dir):
    _, _, d = convnext_dir
    with pytest.raises(hf.CheckpointError, match="differs"):
        build_vision("dinov3_convnext_tiny", 32).load(d)


def test_hf_cache_layout_and_sharded_index(tmp_path, monkeypatch, convnext_dir):
    """A hub id resolves through huggingface_hub's cache (refs/main's snapshot), offline, with shards."""
    import socket

    from huggingface_hub import constants
    spec, params, d = convnext_dir
    repo = tmp_path / "hub" / "models--owner--net"
    snap = repo / "snapshots" / "abc123"
    snap.mkdir(parents=True)
    (repo / "snapshots" / "newer").mkdir()            # not what refs/main names: never chosen
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text("abc123")
    t = hf.read_safetensors_dir(d)
    keys = sorted(t)
    half = len(keys) // 2
    save_file({k: t[k] for k in keys[:half]}, str(snap / "model-00001-of-00002.safetensors"))
    save_file({k: t[k] for k in keys[half:]}, str(snap / "model-00002-of-00002.safetensors"))
    (snap / "model.safetensors.index.json").write_text(json.dumps({"weight_map": {
        k: f"model-0000{1 + (i >= half)}-of-00002.safetensors" for i, k in enumerate(keys)}}))
    (snap / "config.json").write_text((d / "config.json").read_text())

    def no_network(*a, **k):
        raise AssertionError("resolve_checkpoint_dir opened a connection")
    monkeypatch.setattr(socket.socket, "connect", no_network)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))  # what $HF_HUB_CACHE sets at start-up
    assert hf.resolve_checkpoint_dir("owner/net").resolve() == snap.resolve()
    assert hf.resolve_checkpoint_dir("owner/net", cache_dir=tmp_path / "hub").resolve() == snap.resolve()
    back = spec.load("owner/net")
    assert jax.tree.all(jax.tree.map(lambda a, b: np.array_equal(np.asarray(a), b), params, back))
    with pytest.raises(hf.CheckpointError, match="not found locally") as e:
        hf.read_safetensors_dir("owner/other")
    assert str(tmp_path / "hub") in str(e.value)                  # names the cache it searched
    (repo / "refs" / "main").write_text("gone")                  # refs/main names no snapshot: not found
    with pytest.raises(hf.CheckpointError, match="not found locally"):
        hf.resolve_checkpoint_dir("owner/net")
    with pytest.raises(hf.CheckpointError, match="neither"):
        hf.read_safetensors_dir(tmp_path / "hub")
    with pytest.raises(hf.CheckpointError, match="neither"):
        hf.resolve_checkpoint_dir("a/b/c")
    with pytest.raises(hf.CheckpointError, match="nor a valid hub id"):
        hf.resolve_checkpoint_dir("owner/bad name!")


def test_layout_conversions():
    rng = np.random.default_rng(0)
    w = rng.normal(size=(8, 3, 4, 5))
    assert hf.to_flax("conv", w).shape == (4, 5, 3, 8)
    np.testing.assert_array_equal(hf.to_hub("conv", hf.to_flax("conv", w)), w)
    assert hf.to_flax("conv", rng.normal(size=(16, 1, 7, 7))).shape == (7, 7, 1, 16)  # depthwise
    lin = rng.normal(size=(6, 2))
    np.testing.assert_array_equal(hf.to_flax("linear", lin), lin.T)
    assert hf.hub_shape("linear", (2, 6)) == (6, 2)
    with pytest.raises(ValueError, match="unknown conversion"):
        hf.to_flax("transpose", lin)


def test_rules_cover_every_param():
    for name in ("dinov3_convnext_base", "dinov3_vit_base", "convnext_test", "vit_test"):
        spec = build_vision(name, 64)
        hf.check_rules_cover(spec.rules(), spec.param_shapes())
    cfg = NeoBERTConfig()
    hf.check_rules_cover(neobert_rules(cfg), neobert_shapes(cfg))
    with pytest.raises(hf.CheckpointError, match="unmapped"):
        hf.check_rules_cover(neobert_rules(cfg)[:-1], neobert_shapes(cfg))


def test_neobert_export_round_trip(tmp_path):
    cfg = NeoBERTConfig(vocab_size=50, hidden_size=16, num_hidden_layers=2, num_attention_heads=2,
                        intermediate_size=32)
    shapes = neobert_shapes(cfg)
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda s: rng.normal(size=s.shape).astype(np.float32), shapes)
    tensors = hf.export_with_rules(params, neobert_rules(cfg), prefix="model.")
    assert tensors["model.transformer_encoder.0.qkv.weight"].shape == (48, 16)
    hf.write_safetensors_dir(tmp_path, tensors, cfg.hub_config())
    from dem_jax.language import load_neobert
    _, back = load_neobert(tmp_path)
    assert jax.tree.all(jax.tree.map(np.array_equal, params, back))
