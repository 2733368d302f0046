"""A second, tiny text encoder built offline (test helper): a 2-layer BERT with a WordPiece
tokenizer trained in-process, saved as a sentence-transformers folder (mean pooling, normalised).

Its embedding size (32 by default) differs from the default encoder's 384, so re-embedding a store
with it changes the store's encoder id and dimension. Weights are random (seeded): vectors are
deterministic functions of the text, which is all a test of the plumbing needs.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

CORPUS = [
    "a pedestrian crosses in front slow down and yield",
    "keep the lane and maintain a safe distance from the vehicle ahead",
    "the traffic light is red prepare to stop at the line",
    "turn left at the intersection after the oncoming car passes",
    "a cyclist on the right merge carefully and change lane left",
    "drive carefully near the parked truck accelerate gently when clear",
]
WORDS = sorted({w for line in CORPUS for w in line.split()})


def phrase(seed: int, n: int = 6) -> str:
    """A made-up strategy of ``n`` words the encoder's vocabulary knows (deterministic in ``seed``)."""
    return " ".join(np.random.default_rng(seed).choice(WORDS, n))


def build_tiny_encoder(folder: str | Path, *, hidden: int = 32, layers: int = 2, seed: int = 0) -> Path:
    """Write the encoder to ``folder`` (created) and return it; same arguments give the same folder."""
    import torch
    from sentence_transformers import SentenceTransformer

    try:  # sentence-transformers >= 6 moved the modules
        from sentence_transformers.sentence_transformer import modules as models
    except ImportError:  # pragma: no cover - older versions
        from sentence_transformers import models
    from tokenizers import (
        Tokenizer,
        decoders,
        normalizers,
        pre_tokenizers,
        processors,
        trainers,
    )
    from tokenizers.models import WordPiece
    from transformers import BertConfig, BertModel, BertTokenizerFast

    folder = Path(folder)
    hf = folder.with_name(folder.name + "-hf")
    tok = Tokenizer(WordPiece(unk_token="[UNK]"))
    tok.normalizer = normalizers.BertNormalizer(lowercase=True)
    tok.pre_tokenizer = pre_tokenizers.BertPreTokenizer()
    tok.decoder = decoders.WordPiece()
    trainer = trainers.WordPieceTrainer(vocab_size=300, special_tokens=["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]"])
    tok.train_from_iterator(CORPUS * 4, trainer)
    cls, sep = tok.token_to_id("[CLS]"), tok.token_to_id("[SEP]")
    tok.post_processor = processors.TemplateProcessing(single="[CLS] $A [SEP]", pair="[CLS] $A [SEP] $B [SEP]",
                                                       special_tokens=[("[CLS]", cls), ("[SEP]", sep)])
    fast = BertTokenizerFast(tokenizer_object=tok, unk_token="[UNK]", pad_token="[PAD]", cls_token="[CLS]",
                             sep_token="[SEP]", mask_token="[MASK]", model_max_length=128)
    torch.manual_seed(seed)
    config = BertConfig(vocab_size=tok.get_vocab_size(), hidden_size=hidden, num_hidden_layers=layers,
                        num_attention_heads=4, intermediate_size=2 * hidden, max_position_embeddings=128)
    BertModel(config).eval().save_pretrained(hf)
    fast.save_pretrained(hf)
    word = models.Transformer(str(hf), max_seq_length=128)
    pool = models.Pooling(word.get_embedding_dimension(), pooling_mode="mean")
    SentenceTransformer(modules=[word, pool, models.Normalize()], device="cpu").save(str(folder))
    return folder


def load_sentence_transformer(folder: str | Path):
    """The folder loaded by sentence-transformers itself (an oracle independent of store.encoder)."""
    from sentence_transformers import SentenceTransformer

    return SentenceTransformer(str(folder), device="cpu", local_files_only=True)


@pytest.fixture(scope="session")
def tiny_encoder_dir(tmp_path_factory) -> Path:
    """A tiny encoder folder, built once per test session (tests/conftest.py shares the fixture)."""
    return build_tiny_encoder(tmp_path_factory.mktemp("enc") / "tiny-encoder")


@pytest.fixture(scope="session")
def tiny_encoder_st(tiny_encoder_dir):
    """The tiny encoder as sentence-transformers loads it."""
    return load_sentence_transformer(tiny_encoder_dir)
