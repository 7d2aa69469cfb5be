"""Language encoders: tokenizer, NeoBERT (spec reference), BERT / MiniLM parity, the encoder interface."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from transformers import AutoTokenizer, BertConfig as HFBertConfig, BertModel

from dem_jax.checkpoints import hf
from dem_jax.language import (BertConfig, NeoBERTConfig, bert_tokenizer,
                              load_bert, load_neobert, make_language_encoder, minilm_dir,
                              neobert_rules, neobert_shapes, tokenize)
from dem_jax.language.neobert import apply_rope_interleaved, rope_freqs
from dem_jax.language.tokenizer import batch_tokenizer
from tests._reference_models import neobert_random_state_dict, neobert_reference, randomize_

SENTENCES = ["open the left drawer", "Pick up the red mug and place it in the sink.",
             "turn on the microwave", "Close the cabinet door on the right side of the kitchen counter",
             "Hello world, this is NeoBERT's tokenizer!"]
TINY = dict(vocab=97, hidden=32, layers=3, heads=4, intermediate=64)


def _tiny_neobert_dir(tmp_path):
    sd = neobert_random_state_dict(**TINY)
    cfg = NeoBERTConfig(vocab_size=97, hidden_size=32, num_hidden_layers=3, num_attention_heads=4,
                        intermediate_size=64)
    hf.write_safetensors_dir(tmp_path, {k: v.numpy() for k, v in sd.items()}, cfg.hub_config())
    return sd, cfg


def test_tokenizer_matches_transformers():
    tok = bert_tokenizer()
    assert tok("hello world")["input_ids"] == [101, 7592, 2088, 102]
    ids, mask = tokenize(tok, SENTENCES)
    assert ids.shape == (5, 32) and ids.dtype == np.int32 and mask.dtype == bool
    assert mask[0].sum() == 6
    ref = AutoTokenizer.from_pretrained(minilm_dir())(SENTENCES, padding="max_length", max_length=32,
                                                      truncation=True)
    np.testing.assert_array_equal(ids, np.asarray(ref["input_ids"]))
    np.testing.assert_array_equal(mask, np.asarray(ref["attention_mask"], bool))
    long_ids, long_mask = tokenize(tok, ["word " * 100])
    assert long_mask.all() and long_ids[0, 0] == 101 and long_ids[0, -1] == 102


def test_batch_tokenizer_matches_tokenize():
    tok = bert_tokenizer()
    texts = SENTENCES + ["", "Put the MUG in the cafe's cabinet, please!", "word " * 100, " tabs\tand\nnewlines ",
                         "\u00fcn\u00efc\u00f6d\u00e9 \u4e2d\u6587 \U0001f642"]
    for n in (32, 8):
        ids, mask = batch_tokenizer(tok, n)(texts)
        ref_ids, ref_mask = tokenize(tok, texts, n)
        assert ids.dtype == np.int32 and mask.dtype == bool and ids.shape == (len(texts), n)
        np.testing.assert_array_equal(ids, ref_ids)
        np.testing.assert_array_equal(mask, ref_mask)
    assert batch_tokenizer(tok)([])[0].shape == (0, 32)
    with pytest.raises(TypeError):
        batch_tokenizer(tok)([3])
    with pytest.raises(ValueError, match="max_tokens must be >= 2"):
        tokenize(tok, texts, 1)
    with pytest.raises(ValueError, match="max_tokens must be >= 2"):
        batch_tokenizer(tok, 1)
    with pytest.raises(ValueError, match="max_tokens must be >= 2"):  # no Rust backend: checked when built too
        batch_tokenizer(object(), 1)


def test_neobert_full_size_count_and_released_keys_load_strictly():
    cfg = NeoBERTConfig()
    assert cfg.ffn_hidden == 2048
    shapes = neobert_shapes(cfg)
    assert sum(x.size for x in jax.tree.leaves(shapes)) == 221_665_536
    d, f = 768, 2048
    released = {"model.encoder.weight": (30522, d), "model.layer_norm.weight": (d,),
                "decoder.weight": (30522, d), "decoder.bias": (30522,)}
    for i in range(28):
        p = f"model.transformer_encoder.{i}."
        released |= {p + "qkv.weight": (3 * d, d), p + "wo.weight": (d, d), p + "ffn.w12.weight": (2 * f, d),
                     p + "ffn.w3.weight": (d, f), p + "attention_norm.weight": (d,), p + "ffn_norm.weight": (d,)}
    assert len(released) == 172
    assert sum(int(np.prod(s)) for s in released.values()) == 245_136_954
    tensors = {k: jax.ShapeDtypeStruct(s, jnp.float32) for k, s in released.items()}
    kept = hf.validate_tensors(tensors, neobert_rules(cfg), shapes, ignore=("decoder.",))
    assert len(kept) == 170
    del tensors["model.transformer_encoder.27.ffn.w3.weight"]
    with pytest.raises(hf.CheckpointError, match="transformer_encoder.27.ffn.w3.weight"):
        hf.validate_tensors(tensors, neobert_rules(cfg), shapes, ignore=("decoder.",))


def test_rope_equals_complex_rotation():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 7, 3, 16)).astype(np.float32)
    cos, sin = rope_freqs(7, 16)
    out = np.asarray(apply_rope_interleaved(jnp.asarray(x), cos, sin))
    z = x[..., 0::2].astype(np.float64) + 1j * x[..., 1::2]
    ang = np.arange(7)[:, None] * 10000.0 ** (-np.arange(0, 16, 2) / 16)
    zr = z * np.exp(1j * ang)[None, :, None, :]
    ref = np.stack([zr.real, zr.imag], -1).reshape(x.shape)
    print("rope vs complex rotation max|diff|:", np.abs(out - ref).max())
    assert np.abs(out - ref).max() <= 1e-6
    assert np.abs(out[:, 0] - x[:, 0]).max() == 0  # position 0 is not rotated


def test_neobert_matches_spec_reference_and_padding(tmp_path):
    sd, cfg = _tiny_neobert_dir(tmp_path)
    module, params = load_neobert(tmp_path)
    assert module.config == cfg
    rng = np.random.default_rng(1)
    ids = rng.integers(1, 97, (3, 11)).astype(np.int32)
    mask = np.ones((3, 11), bool)
    mask[1, 7:] = False
    mask[2, 4:] = False
    ids[~mask] = 0
    out = np.asarray(jax.jit(module.apply)({"params": params}, ids, mask))
    ref = neobert_reference(sd, torch.from_numpy(ids).long(), torch.from_numpy(mask), heads=4).numpy()
    print("neobert vs spec reference max|diff|:", np.abs(out - ref)[mask].max())
    assert np.abs(out - ref)[mask].max() <= 1e-5
    single = np.asarray(module.apply({"params": params}, ids[1:2, :7], mask[1:2, :7]))
    print("neobert unpadded vs padded row max|diff|:", np.abs(single[0] - out[1, :7]).max())
    assert np.abs(single[0] - out[1, :7]).max() <= 1e-5


def test_bert_port_matches_transformers_random(tmp_path):
    hcfg = HFBertConfig(vocab_size=120, hidden_size=48, num_hidden_layers=2, num_attention_heads=4,
                        intermediate_size=96, max_position_embeddings=40)
    torch.manual_seed(0)
    tm = randomize_(BertModel(hcfg, add_pooling_layer=True))
    tm.save_pretrained(tmp_path)
    module, params = load_bert(tmp_path)
    ids = np.random.default_rng(0).integers(1, 120, (2, 9)).astype(np.int32)
    mask = np.ones((2, 9), bool)
    mask[1, 5:] = False
    with torch.no_grad():
        ref = tm(input_ids=torch.from_numpy(ids).long(), attention_mask=torch.from_numpy(mask).long()
                 ).last_hidden_state.numpy()
    out = np.asarray(module.apply({"params": params}, ids, mask))
    print("bert port vs transformers max|diff|:", np.abs(out - ref)[mask].max())
    assert np.abs(out - ref)[mask].max() <= 1e-5


def test_minilm_real_weights_match_transformers():
    enc = make_language_encoder("minilm")
    assert (enc.dim, enc.max_tokens) == (384, 32)
    ids, mask = enc.tokenize(SENTENCES)
    ref_tok = AutoTokenizer.from_pretrained(minilm_dir())(SENTENCES, padding=True, truncation=True,
                                                          max_length=32, return_tensors="pt")
    L = ref_tok["input_ids"].shape[1]
    np.testing.assert_array_equal(ids[:, :L], ref_tok["input_ids"].numpy())
    assert not mask[:, L:].any()
    tm = BertModel.from_pretrained(minilm_dir()).eval()
    with torch.no_grad():
        ref = tm(**ref_tok).last_hidden_state.numpy()
    tokens, m = enc.encode(SENTENCES)
    tokens = np.asarray(tokens)
    valid = ref_tok["attention_mask"].numpy().astype(bool)
    print("minilm real weights vs transformers max|diff|:", np.abs(tokens[:, :L] - ref)[valid].max())
    assert np.abs(tokens[:, :L] - ref)[valid].max() <= 1e-4
    assert (tokens[~np.asarray(m)] == 0).all()


def test_encoder_interface_cache_and_truncation(tmp_path):
    _tiny_neobert_dir(tmp_path)
    enc = make_language_encoder("neobert", checkpoint=tmp_path)
    calls = []
    jit_apply = enc._jit_apply
    enc._jit_apply = lambda *a: calls.append(len(a[1])) or jit_apply(*a)
    texts = ["open the drawer", "close it", "open the drawer", "x " * 80]
    tokens, mask = enc.encode(texts)
    assert tokens.shape == (4, 32, 32) and tokens.dtype == jnp.float32 and mask.dtype == jnp.bool_
    assert mask[3].all() and int(mask[1].sum()) == 4
    assert (np.asarray(tokens)[~np.asarray(mask)] == 0).all()
    np.testing.assert_array_equal(tokens[0], tokens[2])
    tokens2, _ = enc.encode(["close it", "open the drawer"])
    np.testing.assert_array_equal(tokens2[0], tokens[1])
    assert calls == [3] and enc.cache_size == 3
    ids, m = enc.tokenize(texts[:2])
    short = jax.jit(enc.apply)(enc.params, ids[:, :8], m[:, :8])
    np.testing.assert_allclose(short[0], tokens[:2], atol=1e-6)
    with pytest.raises(ValueError, match="exceed max_tokens"):
        enc.apply(enc.params, np.zeros((1, 33), np.int32), np.ones((1, 33), bool))


def test_ablation_encoders_and_errors():
    oh = make_language_encoder("one_hot", task_names=["open_drawer", "close_drawer", "turn_on_sink"],
                               aliases={"open the left drawer": "open_drawer"})
    tokens, mask = oh.encode(["close_drawer", "open the left drawer"])
    assert oh.dim == 3 and tokens.shape == (2, 1, 3) and mask.all()
    np.testing.assert_array_equal(tokens[:, 0], [[0, 1, 0], [1, 0, 0]])
    oh2 = make_language_encoder("one_hot", task_names={"open it": "a", "shut it": "b"})
    np.testing.assert_array_equal(oh2.encode(["shut it"])[0][0, 0], [0, 1])
    with pytest.raises(ValueError, match="unknown task"):
        oh.encode(["fly"])
    none = make_language_encoder("none", dim=4)
    t, m = none.encode(["anything", "else"])
    assert t.shape == (2, 1, 4) and not np.asarray(t).any() and m.all()
    with pytest.raises(ValueError, match="unknown language encoder"):
        make_language_encoder("gpt")
    with pytest.raises(ValueError, match="needs task_names"):
        make_language_encoder("one_hot")
    with pytest.raises(TypeError, match="strings"):
        none.encode([3])
    with pytest.raises(hf.CheckpointError, match="not found locally"):
        make_language_encoder("neobert", checkpoint="nobody/nothing")


def test_random_init_bert_and_neobert_shapes():
    shapes = jax.eval_shape(lambda: make_language_encoder("minilm", random_init=True).params)
    assert sum(x.size for x in jax.tree.leaves(shapes)) == 22_713_216  # all-MiniLM-L6-v2 BertModel size
    for kind, cfg in (("bert", BertConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                                          intermediate_size=64, vocab_size=30522)),
                      ("neobert", NeoBERTConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                                                intermediate_size=64))):
        enc = make_language_encoder(kind, random_init=True, config=cfg)
        assert enc.kind == kind
        tokens, mask = enc.encode(["open the left drawer"])
        assert tokens.shape == (1, 32, 32) and int(mask.sum()) == 6
        assert np.isfinite(np.asarray(tokens)).all() and np.asarray(tokens[0, :6]).std() > 0
        # checkpoint="random" (config files) is the same deterministic random model
        again = make_language_encoder(kind, checkpoint="random", config=cfg)
        np.testing.assert_array_equal(np.asarray(again.encode(["open the left drawer"])[0]), np.asarray(tokens))
    with pytest.raises(ValueError, match="not both"):
        make_language_encoder("bert", checkpoint="random", random_init=True)
