"""Tests of dem-v1 checkpoint import / export (dem_jax/checkpoints/torch_io.py) against the reference key layout."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dem_jax.checkpoints.hf import CheckpointError  # noqa: E402
from dem_jax.heads.transformer import TokenTransformer, init_head, make_head  # noqa: E402
from dem_jax.normalization import Normalizer, chain  # noqa: E402
from _tiny import tiny_config  # noqa: E402
from dem_jax.policy import InferenceOptions, Policy  # noqa: E402
from dem_jax.checkpoints.torch_io import (head_from_state_dict, head_to_state_dict, load_dem, policy_from_checkpoint,  # noqa: E402
                              read_dem, save_dem)

TINY = dict(vis_dim=8, lang_dim=6, proprio_dim=5, action_dim=3, chunk=4, dim=16, depth=2, heads=2)


def spec_shapes(vis=512, lang=768, prop=16, A=12, H=16, d=768, depth=8):
    """Key -> torch shape of ``MeanFlowTokenHead``, written from the reference description (§1)."""
    s = {"vis_proj.weight": (d, vis), "vis_proj.bias": (d,), "lang_proj.weight": (d, lang), "lang_proj.bias": (d,),
         "prop_proj.weight": (d, prop), "prop_proj.bias": (d,), "modality": (3, d), "pos": (1, H, d),
         "a_in.weight": (d, A), "a_in.bias": (d,), "out.weight": (A, d), "out.bias": (A,)}
    for e in ("r_emb", "t_emb"):
        for j in ("1", "3"):
            s[f"{e}.{j}.weight"], s[f"{e}.{j}.bias"] = (d, d), (d,)
    for i in range(depth):
        p = f"blocks.{i}."
        for k, (o, n) in {"ada_block.attn.qkv": (3 * d, d), "ada_block.attn.proj": (d, d),
                          "ada_block.mlp.0": (4 * d, d), "ada_block.mlp.2": (d, 4 * d), "ada_block.ada.1": (6 * d, d),
                          "cross.q": (d, d), "cross.kv": (2 * d, d), "cross.proj": (d, d)}.items():
            s[p + k + ".weight"], s[p + k + ".bias"] = (o, n), (o,)
        s[p + "gate"] = (d,)
    return s


def _template(head):
    return jax.eval_shape(lambda k: init_head(head, k), jax.random.key(0))["params"]


def _random_sd(shapes, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {k: 0.3 * torch.randn(v, generator=g) for k, v in shapes.items()}


def test_new100m_template_matches_reference_layout():
    head = make_head("new100m", vis_dim=512, lang_dim=768)
    sd = head_to_state_dict(jax.tree.map(lambda s: np.zeros(s.shape, np.float32), _template(head)))
    assert len(sd) == 156
    assert {k: v.shape for k, v in sd.items()} == spec_shapes()


def test_round_trip_identical_and_strict_errors():
    shapes = spec_shapes(8, 6, 5, 3, 4, 16, 2)
    sd = _random_sd(shapes)
    head = TokenTransformer(**TINY)
    params = head_from_state_dict({"head." + k: v for k, v in sd.items()}, _template(head), "head.")
    back = head_to_state_dict(params)
    assert sorted(back) == sorted(sd)
    for k in sd:
        np.testing.assert_array_equal(back[k], sd[k].numpy(), err_msg=k)
    missing = dict(sd)
    del missing["blocks.1.cross.kv.weight"]
    with pytest.raises(CheckpointError, match=r"missing keys \(1\): blocks.1.cross.kv.weight"):
        head_from_state_dict(missing, _template(head))
    with pytest.raises(CheckpointError, match="unexpected keys.*blocks.2.gate"):
        head_from_state_dict({**sd, "blocks.2.gate": torch.zeros(16)}, _template(head))
    with pytest.raises(CheckpointError, match="shape mismatches.*out.weight"):
        head_from_state_dict({**sd, "out.weight": torch.zeros(16, 3)}, _template(head))


def _torch_head(sd, z, r, t, vis, lang, lmask, prop, d, heads, depth):
    """The head's forward pass in torch, written from the reference description (§1)."""
    F = torch.nn.functional
    lin = lambda x, k: F.linear(x, sd[k + ".weight"], sd[k + ".bias"])  # noqa: E731
    ln = lambda x: F.layer_norm(x, (d,), eps=1e-5)  # noqa: E731
    b = z.shape[0]
    ctx = torch.cat([lin(vis, "vis_proj") + sd["modality"][0], lin(lang, "lang_proj") + sd["modality"][1],
                     lin(prop, "prop_proj")[:, None] + sd["modality"][2]], 1)
    mask = torch.cat([torch.ones(b, vis.shape[1], dtype=torch.bool), lmask, torch.ones(b, 1, dtype=torch.bool)], 1)

    def emb(x):
        half = d // 2
        a = x[:, None] * torch.exp(-math.log(10000.0) * torch.arange(half) / half)
        return torch.cat([torch.sin(a), torch.cos(a)], -1)

    def attn(q, k, v, m=None):
        sp = lambda x: x.reshape(b, x.shape[1], heads, d // heads).transpose(1, 2)  # noqa: E731
        q, k, v = sp(q), sp(k), sp(v)
        s = q @ k.transpose(-1, -2) / math.sqrt(d // heads)
        if m is not None:
            s = s.masked_fill(~m[:, None, None, :], float("-inf"))
        return (s.softmax(-1) @ v).transpose(1, 2).reshape(b, -1, d)

    c = sum(lin(F.gelu(lin(emb(x), f"{e}.1")), f"{e}.3") for x, e in ((r, "r_emb"), (t, "t_emb")))
    h = lin(z, "a_in") + sd["pos"]
    for i in range(depth):
        p = f"blocks.{i}."
        s1, b1, g1, s2, b2, g2 = [x[:, None] for x in lin(F.silu(c), p + "ada_block.ada.1").chunk(6, -1)]
        q, k, v = lin(ln(h) * (1 + s1) + b1, p + "ada_block.attn.qkv").chunk(3, -1)
        h = h + g1 * lin(attn(q, k, v), p + "ada_block.attn.proj")
        h = h + g2 * lin(F.gelu(lin(ln(h) * (1 + s2) + b2, p + "ada_block.mlp.0")), p + "ada_block.mlp.2")
        k, v = lin(ctx, p + "cross.kv").chunk(2, -1)
        h = h + sd[p + "gate"] * lin(attn(lin(ln(h), p + "cross.q"), k, v, mask), p + "cross.proj")
    return lin(ln(h), "out")


def test_imported_head_matches_torch_forward():
    sd = _random_sd(spec_shapes(8, 6, 5, 3, 4, 16, 2), seed=1)
    sd = {k: v * 0.5 for k, v in sd.items()}
    head = TokenTransformer(**TINY)
    params = {"params": head_from_state_dict(sd, _template(head))}
    g = torch.Generator().manual_seed(2)
    z, vis, lang, prop = (torch.randn(s, generator=g) for s in ((2, 4, 3), (2, 5, 8), (2, 3, 6), (2, 5)))
    r, t = torch.tensor([0.1, 0.5]), torch.tensor([0.7, 0.5])
    lmask = torch.tensor([[True, True, False], [True, True, True]])
    with torch.no_grad():
        want = _torch_head(sd, z, r, t, vis, lang, lmask, prop, 16, 2, 2).numpy()
    j = lambda x: jnp.asarray(x.numpy())  # noqa: E731
    got = head.apply(params, j(z), j(r), j(t), j(vis), j(lang), j(lmask), j(prop), method=TokenTransformer.forward)
    assert np.abs(want).max() > 0.1
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-5)


F32 = InferenceOptions(dtype="float32")


def _policy(**model):
    pol = Policy.create(tiny_config(**{"language": "cached", "language_dim": 6, **model}), jax.random.key(0),
                        options=F32)
    pol.params["head"] = jax.tree.map(lambda x: x + 0.05, pol.params["head"])  # open the gates
    return pol


def _obs():
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (1, 2, 32, 32, 3), dtype=np.uint8), rng.normal(size=(1, 5)).astype(np.float32)


def test_policy_save_load_round_trip(tmp_path):
    pol = _policy()
    pol.set_normalizers(action=chain(Normalizer.from_quantiles([-1, 0, 2], [1, 4, 2]),
                                     Normalizer.from_mean_std([0.1, 0.2, 0.3], [1, 2, 3])),
                        state=Normalizer.from_mean_std(np.arange(5.0), np.ones(5) * 2))
    path = tmp_path / "pol.pt"
    save_dem(pol, path)
    ck = read_dem(path)
    # reading needs no PyTorch (dem_jax.checkpoints.pth): the same dict with torch unimportable
    import sys
    saved = sys.modules.pop("torch")
    try:
        sys.modules["torch"] = None  # `import torch` raises ImportError
        no_torch = read_dem(path)
    finally:
        sys.modules["torch"] = saved
    assert {k: v for k, v in no_torch.items() if k != "state_dict"} == {k: v for k, v in ck.items() if k != "state_dict"}
    assert all(np.array_equal(no_torch["state_dict"][k], torch.load(path, weights_only=True)["state_dict"][k].numpy())
               for k in ck["state_dict"])
    assert ck["format"] == "dem-v1" and ck["normalizers"] == {"action": 2, "proprio": 1}
    assert ck["omitted_prefixes"] == ["language."]
    keys = set(ck["state_dict"])
    assert {"action_norm.stages.1.scale", "proprio_norm.constant", "head.blocks.1.gate"} <= keys
    assert all(k.startswith(("head.", "vision.model.", "action_norm.", "proprio_norm.")) for k in keys)
    # the layout the official package writes under transformers >= 5: stages under the inner model.
    assert "vision.model.model.stages.0.downsample_layers.0.weight" in keys
    assert "vision.model.layer_norm.weight" in keys and not any(k.startswith("vision.model.stages.") for k in keys)
    assert ck["config"]["head_size"] == "custom" and "vision_encoder" in ck["config"]
    pol2 = load_dem(path, language="cached", language_dim=6, options=F32)
    for a, b in zip(jax.tree.leaves(pol.params), jax.tree.leaves(pol2.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    imgs, st = _obs()
    lang = (jnp.ones((1, 2, 6)), jnp.ones((1, 2), bool))
    z0 = jnp.ones((1, 4, 3))
    np.testing.assert_array_equal(np.asarray(pol.act(imgs, st, lang, z0=z0)), np.asarray(pol2.act(imgs, st, lang, z0=z0)))
    with pytest.raises(TypeError, match="unknown override 'bogus'"):
        load_dem(path, bogus=1)
    bad = {**ck, "state_dict": {**ck["state_dict"], "extra.weight": np.zeros(2)}}
    with pytest.raises(CheckpointError, match="extra.weight"):
        policy_from_checkpoint(bad, language="cached", language_dim=6)
    sd = dict(ck["state_dict"])
    del sd["vision.model.layer_norm.weight"]
    with pytest.raises(CheckpointError, match="layer_norm.weight"):
        policy_from_checkpoint({**ck, "state_dict": sd}, language="cached", language_dim=6)
    torch.save({"format": "other"}, tmp_path / "x.pt")
    with pytest.raises(CheckpointError, match="not a dem-v1"):
        read_dem(tmp_path / "x.pt")


def test_older_transformers_layout_imports_too(tmp_path):
    """Files written under transformers 4 hold the ConvNeXt stages at vision.model.stages.*: same weights."""
    pol = _policy()
    save_dem(pol, tmp_path / "p.pt")
    ck = read_dem(tmp_path / "p.pt")
    old = {k.replace("vision.model.model.", "vision.model."): v for k, v in ck["state_dict"].items()}
    pol2 = policy_from_checkpoint({**ck, "state_dict": old}, language="cached", language_dim=6)
    for a, b in zip(jax.tree.leaves(pol.params["vision"]), jax.tree.leaves(pol2.params["vision"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _neobert_dir(path, rope_theta):
    """A tiny random NeoBERT checkpoint dir (model.safetensors with hub names + config.json)."""
    from dem_jax.checkpoints import hf
    from dem_jax.language import make_language_encoder
    from dem_jax.language.neobert import NeoBERTConfig, neobert_rules
    cfg = NeoBERTConfig(hidden_size=16, num_hidden_layers=2, num_attention_heads=2, intermediate_size=24,
                        rope_theta=rope_theta)
    enc = make_language_encoder("neobert", random_init=True, config=cfg, seed=3)
    tensors = hf.export_with_rules(jax.device_get(enc.params), neobert_rules(cfg), "model.")
    hf.write_safetensors_dir(path, tensors, cfg.hub_config())
    return enc


def test_official_file_with_local_dirs_and_an_unnamed_head_imports_as_it_is(tmp_path):
    """An official-layout dem-v1 file: transformers-5 vision keys, a head of no preset size (dims read from the
    state dict), vision_model_name a local HF config dir (its architecture), language_model a local NeoBERT dir
    (omitted from the file; rope_theta read from its config.json). No overrides: same actions as the policy saved."""
    from dem_jax.vision import build_vision
    vis_dir = tmp_path / "vision"
    build_vision("convnext_test", 32).export(_policy().params["vision"], vis_dir)  # a config.json + weights
    lm = tmp_path / "neobert"
    enc = _neobert_dir(lm, rope_theta=5e5)
    pol = Policy.create(tiny_config(language="neobert", language_checkpoint=str(lm), head_dim=128, head_heads=2),
                        jax.random.key(1), options=F32)
    pol.params["head"] = jax.tree.map(lambda x: x + 0.05, pol.params["head"])
    sd, _ = __import__("dem_jax.checkpoints.torch_io", fromlist=["x"]).policy_state_dict(pol)
    dem = {"vision_encoder": "dinov3_convnext_base", "vision_model_name": str(vis_dir), "image_size": 32,
           "language_model": str(lm), "language_backend": "neobert", "head_size": "new100m", "proprio_dim": 5,
           "action_dim": 3, "chunk": 4, "ratio_r_eq_t": 0.5, "dispersive_weight": 0.25, "dispersive_tau": 0.5}
    torch.save({"format": "dem-v1", "config": dem, "state_dict": {k: torch.from_numpy(np.array(v)) for k, v in sd.items()},
                "omitted_prefixes": ["language."], "normalizers": {"action": 1, "proprio": 1}}, tmp_path / "o.pt")
    got = load_dem(tmp_path / "o.pt", options=F32)
    m = got.config["model"]
    assert (m["vision"], m["head_size"], m["head_dim"], m["head_depth"], m["head_heads"]) == ("convnext_test", "custom", 128, 2, 2)
    assert got.language.kind == "neobert" and got.language.config.rope_theta == 5e5
    assert enc.config.rope_theta == 5e5
    imgs, st = _obs()
    z0 = jax.random.normal(jax.random.key(2), (1, 4, 3))
    a, b = np.asarray(pol.act(imgs, st, "open the drawer", z0=z0)), np.asarray(got.act(imgs, st, "open the drawer", z0=z0))
    assert np.abs(a - np.asarray(z0)).max() > 0.01
    np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-6)


def test_neobert_config_fields_that_change_the_network_are_read_or_refused():
    from dem_jax.language.neobert import NeoBERTConfig
    assert NeoBERTConfig.from_hub_config({"rope_theta": 500000.0, "norm_eps": 1e-6}).rope_theta == 500000.0
    with pytest.raises(ValueError, match="does not implement.*ngpt"):
        NeoBERTConfig.from_hub_config({"ngpt": True})
    with pytest.raises(ValueError, match="dim_head"):
        NeoBERTConfig.from_hub_config({"dim_head": 32})
