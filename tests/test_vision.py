"""DINOv3 ConvNeXt / ViT: parity with transformers' torch models, counts, preprocessing, bf16."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from transformers import (DINOv3ConvNextConfig, DINOv3ConvNextModel, DINOv3ViTConfig,
                          DINOv3ViTModel)

from dem_jax.vision import build_vision, preprocess_images
from dem_jax.vision.convnext import ConvNeXt
from dem_jax.vision.vit import DINOv3ViT
from tests._reference_models import randomize_, to_nchw_normalized

TOL = 1e-4


def _images(b, h, w, seed=0):
    return np.random.default_rng(seed).uniform(0, 1, (b, h, w, 3)).astype(np.float32)


def _torch_convnext(spec, seed=0):
    c = spec.config
    cfg = DINOv3ConvNextConfig(depths=list(c.depths), hidden_sizes=list(c.hidden_sizes))
    torch.manual_seed(seed)
    return randomize_(DINOv3ConvNextModel(cfg), seed)


def _torch_vit(spec, seed=0):
    cfg = DINOv3ViTConfig(**{k: v for k, v in spec.config.hub_config().items()
                             if k not in ("model_type", "architectures")})
    cfg._attn_implementation = "eager"
    torch.manual_seed(seed)
    return randomize_(DINOv3ViTModel(cfg), seed)


def _convnext_parity(name, size, tmp_path, batch):
    spec = build_vision(name, size)
    tm = _torch_convnext(spec)
    tm.save_pretrained(tmp_path)
    params = spec.load(tmp_path)
    x = _images(batch, size, size)
    with torch.no_grad():
        ref = tm(to_nchw_normalized(x), output_hidden_states=True)
    out = jax.jit(ConvNeXt(spec.config, return_all=True).apply)({"params": params}, x)
    errs = []
    for k, m in enumerate(out["stages"]):
        errs.append(float(np.abs(np.asarray(m) - ref.hidden_states[k + 1].numpy().transpose(0, 2, 3, 1)).max()))
    errs.append(float(np.abs(np.asarray(out["last_hidden_state"]) - ref.last_hidden_state.numpy()).max()))
    tokens = np.asarray(jax.jit(spec.module.apply)({"params": params}, x))
    h3 = ref.hidden_states[3].numpy()
    errs.append(float(np.abs(tokens - h3.reshape(batch, h3.shape[1], -1).transpose(0, 2, 1)).max()))
    scale = max(float(np.abs(h.numpy()).max()) for h in ref.hidden_states[1:])
    return errs, scale


def _vit_parity(name, hw, tmp_path, batch):
    spec = build_vision(name, hw[0])
    tm = _torch_vit(spec)
    tm.save_pretrained(tmp_path)
    params = spec.load(tmp_path)
    x = _images(batch, *hw)
    with torch.no_grad():
        ref = tm(to_nchw_normalized(x), output_hidden_states=True)
    out = jax.jit(DINOv3ViT(spec.config, return_all=True).apply)({"params": params}, x)
    errs = [float(np.abs(np.asarray(a) - b.numpy()).max())
            for a, b in zip(out["hidden_states"], ref.hidden_states, strict=True)]
    errs.append(float(np.abs(np.asarray(out["last_hidden_state"]) - ref.last_hidden_state.numpy()).max()))
    patches = np.asarray(jax.jit(spec.module.apply)({"params": params}, x))
    errs.append(float(np.abs(patches - ref.last_hidden_state.numpy()[:, 1 + spec.config.num_register_tokens:]).max()))
    return errs


def test_convnext_small_parity(tmp_path):
    errs, scale = _convnext_parity("convnext_test", 64, tmp_path, batch=2)
    print(f"convnext_test max|diff| per output: {errs} (activation scale {scale:.3g})")
    assert scale > 1.0  # random gamma makes every block matter
    assert max(errs) <= TOL, errs


def test_depthwise_taps_equals_grouped_conv():
    """The fused 49-tap depthwise conv has the same params and outputs as the grouped conv."""
    conv = build_vision("convnext_test", 32)
    taps = build_vision("convnext_test", 32, depthwise="taps")
    params = conv.init(jax.random.PRNGKey(1))
    assert jax.tree.structure(params) == jax.tree.structure(taps.init(jax.random.PRNGKey(1)))
    rng = np.random.default_rng(5)
    params = jax.tree.map(lambda p: np.asarray(p) + 0.5 * rng.normal(size=p.shape).astype(np.float32), params)
    x = _images(2, 32, 32, seed=4)
    a = np.asarray(jax.jit(conv.module.apply)({"params": params}, x))
    b = np.asarray(jax.jit(taps.module.apply)({"params": params}, x))
    assert np.abs(a).max() > 1.0
    np.testing.assert_allclose(b, a, atol=1e-4 * np.abs(a).max())
    with pytest.raises(ValueError, match="depthwise"):
        build_vision("convnext_test", 32, depthwise="fft").init(jax.random.PRNGKey(0))


def test_vit_small_parity_square_and_non_square(tmp_path):
    errs = _vit_parity("vit_test", (64, 64), tmp_path / "a", batch=2)
    print("vit_test 64x64 max|diff| per output:", errs)
    assert max(errs) <= TOL, errs
    errs = _vit_parity("vit_test", (48, 80), tmp_path / "b", batch=1)
    print("vit_test 48x80 max|diff| per output:", errs)
    assert max(errs) <= TOL, errs


@pytest.mark.slow
def test_full_base_parity(tmp_path):
    errs, _ = _convnext_parity("dinov3_convnext_base", 256, tmp_path / "c", batch=1)
    print("convnext-base max|diff| per output:", errs)
    assert max(errs) <= TOL, errs
    errs = _vit_parity("dinov3_vit_base", (256, 256), tmp_path / "v", batch=1)
    print("vit-base max|diff| per output:", errs)
    assert max(errs) <= TOL, errs


def test_export_loads_in_transformers(tmp_path):
    spec = build_vision("convnext_test", 32)
    params = spec.init(jax.random.PRNGKey(1))
    rng = np.random.default_rng(2)
    params = jax.tree.map(lambda p: np.asarray(p) + rng.normal(size=p.shape).astype(np.float32), params)
    spec.export(params, tmp_path)
    tm = DINOv3ConvNextModel.from_pretrained(tmp_path).eval()
    x = _images(1, 32, 32)
    with torch.no_grad():
        ref = tm(to_nchw_normalized(x)).last_hidden_state.numpy()
    out = jax.jit(ConvNeXt(spec.config, return_all=True).apply)({"params": params}, x)["last_hidden_state"]
    assert np.abs(np.asarray(out) - ref).max() <= TOL
    back = spec.load(tmp_path)
    assert jax.tree.all(jax.tree.map(lambda a, b: np.array_equal(np.asarray(a), b), params, back))


def test_param_counts():
    count = lambda spec: sum(x.size for x in jax.tree.leaves(spec.param_shapes()))
    assert count(build_vision("dinov3_convnext_base", 256)) == 87_566_464
    vit = build_vision("dinov3_vit_base", 256)
    with torch.device("meta"):
        tm = DINOv3ViTModel(DINOv3ViTConfig(**{k: v for k, v in vit.config.hub_config().items()
                                              if k not in ("model_type", "architectures")}))
    assert count(vit) == sum(p.numel() for p in tm.parameters())
    assert len(jax.tree.leaves(vit.param_shapes())) == len(tm.state_dict())


def test_spec_shapes_and_errors():
    spec = build_vision("dinov3_convnext_base", 256)
    assert (spec.dim, spec.num_tokens(), spec.num_tokens(128)) == (512, 256, 64)
    assert build_vision("dinov3_vit_base", 256).num_tokens() == 256
    assert build_vision("dinov3_convnext_base", 256, out_stage="final").dim == 1024
    with pytest.raises(ValueError, match="unknown vision encoder"):
        build_vision("resnet50", 256)
    with pytest.raises(ValueError, match="multiple of the stride"):
        build_vision("convnext_test", 100)
    s = build_vision("convnext_test", 32)
    with pytest.raises(ValueError, match="expects"):
        s.module.init(jax.random.PRNGKey(0), jnp.zeros((1, 32, 32, 4)))


def test_bf16_compute_fp32_params():
    spec32 = build_vision("convnext_test", 32)
    spec16 = build_vision("convnext_test", 32, dtype=jnp.bfloat16)
    params = spec16.init(jax.random.PRNGKey(0))
    assert all(p.dtype == jnp.float32 for p in jax.tree.leaves(params))
    rng = np.random.default_rng(3)
    params = jax.tree.map(lambda p: np.asarray(p) + 0.5 * rng.normal(size=p.shape).astype(np.float32), params)
    x = _images(2, 32, 32)
    y16 = jax.jit(spec16.module.apply)({"params": params}, x)
    y32 = jax.jit(spec32.module.apply)({"params": params}, x)
    assert y16.dtype == jnp.float32
    rel = float(jnp.linalg.norm(y16 - y32) / jnp.linalg.norm(y32))
    assert 0 < rel < 5e-2


def test_preprocess():
    frames = np.random.default_rng(0).integers(0, 256, (2, 3, 48, 64, 3), dtype=np.uint8)
    out = preprocess_images(frames, 32)
    assert out.shape == (2, 3, 32, 32, 3) and out.dtype == jnp.float32
    ref = torch.nn.functional.interpolate(torch.from_numpy(frames.reshape(6, 48, 64, 3)).permute(0, 3, 1, 2)
                                          .float() / 255, size=(32, 32), mode="bilinear",
                                          align_corners=False, antialias=True)
    assert np.abs(np.asarray(out).reshape(6, 32, 32, 3) - ref.permute(0, 2, 3, 1).numpy()).max() < 2e-3
    assert preprocess_images(frames[0, 0], 64).shape == (64, 64, 3)  # squashed, no crop
    ident = preprocess_images(frames[:, :, :48, :48], 48)
    np.testing.assert_allclose(np.asarray(ident), frames[:, :, :48, :48] / np.float32(255), atol=1e-7)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        preprocess_images(np.full((4, 4, 3), 2.0, np.float32), 4)
    with pytest.raises(ValueError, match="channels last"):
        preprocess_images(np.zeros((3, 4, 4), np.uint8), 4)
