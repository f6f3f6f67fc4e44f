import numpy as np
import pytest
import torch
from transformers import AutoTokenizer

from lerobot_gstvla.dacot.schema import DaCoT, render
from lerobot_gstvla.model.config import ReasoningConfig
from lerobot_gstvla.model.text import (
    build_tokenizer,
    decode_cot,
    encode_cot,
    encode_dacot,
    encode_instructions,
)

TEXTS = [
    "pick up the red cube and put it in the bowl",
    "target centroid: (0.15, -0.08, 0.42) m; waypoints: grasp: [0.00, 0.01, 0.05, 0.00, 0.00, 1.57].",
    "Zürich  naïve \t tabs\nnewline 😀 {weird} <eos> text",
]


@pytest.fixture(scope="module")
def bpe():
    return build_tokenizer(ReasoningConfig(tokenizer="dacot_bpe"))


@pytest.fixture(scope="module")
def byte():
    return build_tokenizer(ReasoningConfig(tokenizer="byte"))


def test_byte_and_bpe_tokenizers_are_lossless_on_any_text(bpe, byte):
    for tok in (bpe, byte):
        for text in TEXTS[:2]:
            assert tok.decode(tok(text, add_special_tokens=False)["input_ids"]) == text
        ids = tok(TEXTS[2], add_special_tokens=False)["input_ids"]
        assert tok.decode(ids, skip_special_tokens=False) == TEXTS[2]
    assert len(byte) == 258 and len(byte(TEXTS[0], add_special_tokens=False)["input_ids"]) == len(TEXTS[0])


def test_saved_tokenizer_reloads_offline_with_identical_ids(tmp_path, bpe):
    bpe.save_pretrained(tmp_path)
    assert (tmp_path / "tokenizer.json").exists()
    again = AutoTokenizer.from_pretrained(tmp_path)
    for text in TEXTS:
        assert again(text)["input_ids"] == bpe(text)["input_ids"]
    assert (again.pad_token_id, again.eos_token_id) == (bpe.pad_token_id, bpe.eos_token_id)
    by_lm = build_tokenizer(ReasoningConfig(tokenizer="lm", tokenizer_name=str(tmp_path)))
    assert by_lm(TEXTS[1])["input_ids"] == bpe(TEXTS[1])["input_ids"]


def test_bpe_is_deterministic_and_several_times_shorter_than_bytes(bpe, byte):
    assert build_tokenizer(ReasoningConfig(tokenizer="dacot_bpe")).get_vocab() == bpe.get_vocab()
    rng = np.random.default_rng(7)
    texts = [render(DaCoT.from_vector(rng.uniform(-0.5, 0.5, 33))) for _ in range(20)]
    n_bpe = np.mean([len(bpe(t)["input_ids"]) for t in texts])
    n_byte = np.mean([len(byte(t)["input_ids"]) for t in texts])
    assert n_byte > 300 and n_bpe < n_byte / 4


def test_encode_cot_ends_with_eos_and_pads_right(bpe):
    ids, mask = encode_cot(bpe, ["target centroid: (0.15, -0.08, 0.42) m.", "a"], 64)
    lengths = mask.sum(1)
    assert ids.shape == (2, int(lengths.max()))
    for row, n in zip(ids, lengths.tolist(), strict=True):
        assert row[n - 1] == bpe.eos_token_id and (row[n:] == bpe.pad_token_id).all()
    assert decode_cot(bpe, ids, mask) == ["target centroid: (0.15, -0.08, 0.42) m.", "a"]
    ids, mask = encode_instructions(bpe, ["open the drawer", "go"], 48)
    assert mask.dtype == torch.bool and not (ids[mask] == bpe.eos_token_id).any()


def test_too_long_text_and_unknown_tokenizer_are_clear_errors(bpe):
    with pytest.raises(ValueError, match="max_cot_tokens"):
        encode_cot(bpe, ["word " * 50], 10)
    with pytest.raises(ValueError, match="max_instruction_tokens"):
        encode_instructions(bpe, ["word " * 50], 10)
    with pytest.raises(ValueError, match="reasoning.tokenizer"):
        build_tokenizer(ReasoningConfig(tokenizer="sentencepiece"))
    with pytest.raises(ValueError, match="bpe_vocab_size"):
        build_tokenizer(ReasoningConfig(tokenizer="dacot_bpe", bpe_vocab_size=100))


def test_encode_dacot_renders_the_configured_thoughts_and_masks_empty_rows(bpe):
    vec, valid = DaCoT(centroid=(0.15, -0.08, 0.42), grasp=(0.0, 0.0, 0.05, 0.0, 0.0, 0.0)).to_vector()
    vectors = torch.tensor(np.stack([vec, vec]))
    valids = torch.tensor(np.stack([valid, np.zeros_like(valid)]))
    cfg = ReasoningConfig(tokenizer="dacot_bpe", thoughts=("c1",))
    ids, mask = encode_dacot(bpe, vectors, valids, cfg)
    assert decode_cot(bpe, ids, mask) == ["target centroid: (0.15, -0.08, 0.42) m.", ""]
    assert not mask[1].any() and (ids[1] == bpe.pad_token_id).all()
