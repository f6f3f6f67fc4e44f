"""Tokenizers and text encoding for the reasoning core (docs/method.md §4-5).

Three tokenizers, chosen by ``ReasoningConfig.tokenizer``:
- ``"lm"``: the language model's own tokenizer, ``AutoTokenizer.from_pretrained(tokenizer_name or lm_name)``.
- ``"byte"``: byte-level, 256 symbols plus ``<pad>`` and ``<eos>``; needs no files.
- ``"dacot_bpe"``: a byte-level BPE trained at construction, deterministically, on DA-CoT texts rendered
  from a fixed-seed set of records plus common instruction words; needs no files. Words are split at
  spaces only, so "(-0.03," is one unit and numbers cost about one token each (~56 tokens per full
  chain against ~360 for "byte"). Lossless on any text because unknown pieces fall back to bytes.
All are ``transformers`` tokenizers; ``save_pretrained`` writes ``tokenizer.json``, which reloads
offline with ``AutoTokenizer.from_pretrained(folder)``.
"""

from __future__ import annotations

import numpy as np
import torch
from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import AutoTokenizer, PreTrainedTokenizerBase, PreTrainedTokenizerFast

from lerobot_gstvla.dacot.schema import DaCoT, render, render_batch
from lerobot_gstvla.model.config import ReasoningConfig

PAD, EOS = "<pad>", "<eos>"
BYTE_VOCAB = 256 + 2  # byte alphabet + <pad>, <eos>
# Corpus of the "dacot_bpe" tokenizer: fixed seed and size, so every construction gives the same vocab.
BPE_CORPUS_SEED = 0
BPE_CORPUS_RECORDS = 1000
INSTRUCTION_WORDS = (
    "pick up place put push pull move slide lift open close turn stack insert grasp reach the a an of on in "
    "into onto to from near next left right front back behind top bottom middle center inside outside "
    "table shelf drawer cabinet door box bowl plate cup mug can bottle block cube ball object target goal "
    "red green blue yellow black white orange purple small large it and then"
)


def _random_record(rng: np.random.Generator) -> DaCoT:
    """A plausible record: object 0.3-1.2 m ahead, centimetre-scale offsets, unit normal, small deltas."""
    normal = rng.normal(size=3)
    normal /= np.linalg.norm(normal)

    def vec(std: float, n: int = 3) -> tuple[float, ...]:
        return tuple(rng.normal(0.0, std, n))

    def waypoint() -> tuple[float, ...]:
        return vec(0.08) + vec(0.3)

    centroid = (rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), rng.uniform(0.3, 1.2))
    return DaCoT(centroid, vec(0.03), tuple(normal), vec(0.2), vec(0.05), waypoint(), waypoint(), waypoint())


def _bpe_corpus(decimals: int) -> list[str]:
    rng = np.random.default_rng(BPE_CORPUS_SEED)
    texts = [render(_random_record(rng), decimals=decimals) for _ in range(BPE_CORPUS_RECORDS)]
    return texts + [INSTRUCTION_WORDS] * 20


def _byte_level_bpe(corpus: list[str], vocab_size: int) -> PreTrainedTokenizerFast:
    tk = Tokenizer(models.BPE())
    # Split before each space (a word keeps its leading space), then map bytes to symbols.
    tk.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(Regex(r" ?[^ ]+| +"), behavior="isolated"),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
        ]
    )
    tk.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=[PAD, EOS],
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tk.train_from_iterator(corpus, trainer)
    return PreTrainedTokenizerFast(tokenizer_object=tk, pad_token=PAD, eos_token=EOS)


def build_tokenizer(cfg: ReasoningConfig) -> PreTrainedTokenizerBase:
    """The tokenizer named by ``cfg.tokenizer``; always has a pad and an eos token."""
    if cfg.tokenizer == "byte":
        return _byte_level_bpe([""], BYTE_VOCAB)
    if cfg.tokenizer == "dacot_bpe":
        if cfg.bpe_vocab_size < BYTE_VOCAB:
            size = cfg.bpe_vocab_size
            raise ValueError(f"reasoning.bpe_vocab_size={size} must be >= {BYTE_VOCAB} (bytes + specials)")
        return _byte_level_bpe(_bpe_corpus(cfg.cot_decimals), cfg.bpe_vocab_size)
    if cfg.tokenizer == "lm":
        name = cfg.tokenizer_name or cfg.lm_name
        if name is None:
            raise ValueError("reasoning.tokenizer='lm' needs reasoning.tokenizer_name or reasoning.lm_name")
        tok = AutoTokenizer.from_pretrained(name)
        if tok.eos_token is None:
            raise ValueError(f"tokenizer {name!r} has no eos token; the DA-CoT needs one to stop generation")
        if tok.pad_token is None:
            tok.pad_token = tok.eos_token  # padding is always masked out, so sharing the id is safe
        return tok
    raise ValueError(f"reasoning.tokenizer={cfg.tokenizer!r}: use 'lm', 'byte' or 'dacot_bpe'")


def _encode(
    tokenizer, texts: list[str], max_len: int, eos: bool, key: str
) -> tuple[torch.Tensor, torch.Tensor]:
    tail = [tokenizer.eos_token_id] if eos else []
    rows = [tokenizer(t, add_special_tokens=False)["input_ids"] + tail for t in texts]
    longest = max((len(r) for r in rows), default=0)
    if longest > max_len:
        raise ValueError(f"a text needs {longest} tokens > reasoning.{key}={max_len}; raise reasoning.{key}")
    ids = torch.full((len(rows), longest), tokenizer.pad_token_id, dtype=torch.long)
    mask = torch.zeros((len(rows), longest), dtype=torch.bool)
    for i, r in enumerate(rows):
        ids[i, : len(r)] = torch.tensor(r, dtype=torch.long)
        mask[i, : len(r)] = True
    return ids, mask  # (B, L) right-padded to the longest row, (B, L) bool


def encode_instructions(tokenizer, texts: list[str], max_len: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Instructions -> (B, Li) ids, (B, Li) bool mask, right-padded; no special tokens."""
    return _encode(tokenizer, texts, max_len, eos=False, key="max_instruction_tokens")


def encode_cot(tokenizer, texts: list[str], max_len: int) -> tuple[torch.Tensor, torch.Tensor]:
    """DA-CoT texts -> (B, Lc) ids ending with EOS, (B, Lc) bool mask, right-padded."""
    return _encode(tokenizer, texts, max_len, eos=True, key="max_cot_tokens")


def encode_dacot(tokenizer, vectors, valids, cfg: ReasoningConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, D) ``observation.dacot`` + (B, D) ``observation.dacot_valid`` -> CoT targets (B, Lc), (B, Lc) bool.

    Renders with ``cfg.thoughts`` and ``cfg.cot_decimals``; a row with nothing valid to say gets an
    all-False mask (no CoT supervision) rather than a lone EOS.
    """
    texts = render_batch(vectors, valids, cfg.thoughts, cfg.cot_decimals)
    ids, mask = encode_cot(tokenizer, texts, cfg.max_cot_tokens)
    empty = torch.tensor([t == "" for t in texts], dtype=torch.bool)
    mask[empty] = False
    return ids.masked_fill(~mask, tokenizer.pad_token_id), mask


def decode_cot(tokenizer, ids: torch.Tensor, mask: torch.Tensor) -> list[str]:
    """(B, Lg) generated ids + (B, Lg) bool mask -> texts, EOS and padding removed."""
    out = []
    for row, keep in zip(ids.tolist(), mask.tolist(), strict=True):
        toks = [t for t, k in zip(row, keep, strict=True) if k and t != tokenizer.eos_token_id]
        out.append(tokenizer.decode(toks, skip_special_tokens=True))
    return out
