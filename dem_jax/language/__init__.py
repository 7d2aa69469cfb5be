"""Language encoders: NeoBERT, BERT-family (MiniLM embedded), one-hot and none ablations."""
from dem_jax.language.bert import Bert, BertConfig, bert_rules
from dem_jax.language.encoder import (KINDS, LanguageEncoder, load_bert, load_neobert,
                                      make_language_encoder, neobert_shapes)
from dem_jax.language.neobert import NeoBERT, NeoBERTConfig, neobert_rules
from dem_jax.language.tokenizer import MAX_TOKENS, bert_tokenizer, minilm_dir, tokenize

__all__ = ["Bert", "BertConfig", "bert_rules", "KINDS", "LanguageEncoder", "load_bert", "load_neobert",
           "make_language_encoder", "neobert_shapes", "NeoBERT", "NeoBERTConfig", "neobert_rules",
           "MAX_TOKENS", "bert_tokenizer", "minilm_dir", "tokenize"]
