"""The lean greedy decode iteration of the DA-CoT (docs/speed.md §2).

One generated token through transformers' decoder forward costs about 1.6 ms on the tiny preset (1.2 ms
even compiled with a static cache, measured): the time goes to per-token framework work (mask building,
cache objects, dozens of module calls, peft's LoRA wrappers), not to arithmetic. This module runs one
iteration (pick the greedy token, feed it through a Llama-style block stack: Qwen2, Llama, Mistral) as a
short list of tensor operations on weights prepared once:

- each self-attention projection with its LoRA update merged (peft's ``get_delta_weight``), and Q, K, V
  stacked into one matrix product;
- K/V in preallocated buffers, written in place at the token's slot; the key mask grows by one entry;
- the model's arithmetic, operation for operation: transformers' RMSNorm (float32 statistics), the
  LM's own rotary embedding table, rotate_half as a roll with the sign folded into sin (exact), the
  residuals folded into ``addmm``, and the DA-CoT cross-attention sublayer on its prepared weights.

``compiled=True`` (``reasoning.decode="compiled"``) runs the same iteration through ``torch.compile``. The
prefill and the final pass (last token and action queries) stay on transformers' forward. The prepared
weights are rebuilt when any of their parameters changes (an optimizer step bumps its version, a move to
another device gives it new storage).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

_BLOCK_PARTS = ("input_layernorm", "post_attention_layernorm", "self_attn", "mlp")
_ATTN_PARTS = ("q_proj", "k_proj", "v_proj", "o_proj")
_MLP_PARTS = ("gate_proj", "up_proj", "down_proj", "act_fn")


# transformers families whose blocks compute exactly what the lean step computes: RMSNorm as weight * x_hat,
# rotary position embedding, no embedding scale, no logit soft-capping in attention.
LEAN_FAMILIES = ("qwen2", "llama", "mistral")


def lean_support(lm: nn.Module) -> str | None:
    """None when the lean step can run ``lm``'s blocks, else the reason it cannot."""
    config = lm.config
    if config.model_type not in LEAN_FAMILIES:
        return f"model_type {config.model_type!r} is not one of {LEAN_FAMILIES}"
    if set(getattr(config, "layer_types", None) or ["full_attention"]) != {"full_attention"}:
        return "it has sliding-window or other non-full attention layers"
    for layer in lm.get_decoder().layers:
        block = getattr(layer, "block", layer)
        attn, mlp = getattr(block, "self_attn", None), getattr(block, "mlp", None)
        if not all(hasattr(block, p) for p in _BLOCK_PARTS) or not all(hasattr(attn, p) for p in _ATTN_PARTS):
            return f"{type(block).__name__} is not a Llama-style block (norms, q/k/v/o projections, MLP)"
        if not all(hasattr(mlp, p) for p in _MLP_PARTS) or any(
            getattr(mlp, p).bias is not None for p in _MLP_PARTS[:3]
        ):
            return f"{type(block).__name__}'s MLP is not a bias-free gated MLP"
        if getattr(attn, "sliding_window", None) is not None:
            return "it uses sliding-window attention"
    return None


def require_lean_support(lm: nn.Module, decode: str) -> None:
    """A ValueError naming the fix when ``reasoning.decode=decode`` cannot run ``lm``."""
    if (reason := lean_support(lm)) is not None:
        raise ValueError(
            f"reasoning.decode={decode!r} cannot run {type(lm).__name__}: {reason}; "
            "set reasoning.decode='transformers' (--policy.reasoning.decode=transformers)"
        )


def _weight(linear: nn.Module) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The effective (weight, bias) of a linear map, with active LoRA adapters merged in."""
    base = getattr(linear, "base_layer", linear)
    weight = base.weight
    if hasattr(linear, "get_delta_weight") and not linear.disable_adapters and not linear.merged:
        for name in linear.active_adapters:
            if name in linear.lora_A:
                weight = weight + linear.get_delta_weight(name)
    return weight, base.bias


def _right(weight: torch.Tensor) -> torch.Tensor:
    """W^T as the right operand of ``mm``: a contiguous copy for small maps (a transposed view costs
    twice the call overhead at batch 1), the view itself for large ones (no second copy of the weights)."""
    return weight.t().contiguous() if weight.numel() <= 1 << 20 else weight.t()


def _rms_norm(x: torch.Tensor, norm: nn.Module) -> torch.Tensor:
    """transformers' RMSNorm (float32 statistics, weight applied in the input dtype)."""
    eps = getattr(norm, "variance_epsilon", getattr(norm, "eps", 1e-6))
    x32 = x.float()
    return norm.weight * (x32 * torch.rsqrt(x32.pow(2).mean(-1, keepdim=True) + eps)).to(x.dtype)


@dataclass
class _Block:
    norm1: nn.Module
    norm2: nn.Module
    qkv: torch.Tensor  # (d, q + 2 kv), Q/K/V with LoRA merged
    qkv_bias: torch.Tensor | None
    o: torch.Tensor  # (q, d)
    o_bias: torch.Tensor | None
    gate: torch.Tensor  # (d, d_mlp)
    up: torch.Tensor
    down: torch.Tensor  # (d_mlp, d)
    act: nn.Module
    heads: int
    kv_heads: int
    head_dim: int
    scaling: float
    # the DA-CoT sublayer
    layer_idx: int
    cross: nn.Module  # CrossAttention
    cross_q: torch.Tensor
    cross_o: torch.Tensor
    cross_gate: torch.Tensor  # tanh(g), a scalar


def _prepare_block(layer: nn.Module) -> _Block:
    block = layer.block
    attn, mlp, cross = block.self_attn, block.mlp, layer.cross_attn
    parts = [_weight(getattr(attn, p)) for p in ("q_proj", "k_proj", "v_proj")]
    weights, biases = [w for w, _ in parts], [b for _, b in parts]
    if any(b is not None for b in biases):
        biases = [torch.zeros_like(w[:, 0]) if b is None else b for w, b in zip(weights, biases, strict=True)]
    o_weight, o_bias = _weight(attn.o_proj)
    heads, kv_heads = weights[0].shape[0] // attn.head_dim, weights[1].shape[0] // attn.head_dim
    return _Block(
        norm1=block.input_layernorm,
        norm2=block.post_attention_layernorm,
        qkv=torch.cat(weights, dim=0).t().contiguous(),
        qkv_bias=None if biases[0] is None else torch.cat(biases, dim=0),
        o=_right(o_weight),
        o_bias=o_bias,
        gate=_right(_weight(mlp.gate_proj)[0]),
        up=_right(_weight(mlp.up_proj)[0]),
        down=_right(_weight(mlp.down_proj)[0]),
        act=mlp.act_fn,
        heads=heads,
        kv_heads=kv_heads,
        head_dim=attn.head_dim,
        scaling=attn.scaling,
        layer_idx=layer.layer_idx,
        cross=cross,
        cross_q=_right(cross.q_proj.weight),
        cross_o=_right(cross.o_proj.weight),
        cross_gate=torch.tanh(layer.gate),
    )


class LeanDecoder:
    """Prepared weights of the LM's blocks plus the per-call K/V buffers; see the module docstring."""

    def __init__(self, lm: nn.Module, compiled: bool = False):
        require_lean_support(lm, "compiled" if compiled else "lean")
        self.lm = lm
        decoder = lm.get_decoder()
        self.rotary = decoder.rotary_emb
        self.final_norm = decoder.norm
        self.embedding = lm.get_input_embeddings()
        self.softcap = getattr(lm.config, "final_logit_softcapping", None)
        self._versions: list[tuple[int, int]] | None = None
        self.blocks: list[_Block] = []
        # decode="compiled": the same step through torch.compile (C++ wrapper: no Python between the
        # kernels); the first call of each batch size compiles (tens of seconds on a CPU)
        self.compiled = compiled
        self._advance = (
            torch.compile(self.advance, dynamic=False, fullgraph=True, options={"cpp_wrapper": True})
            if compiled
            else self.advance
        )

    @torch.no_grad()
    def refresh(self) -> None:
        """Re-prepare the merged weights if any block parameter changed since the last call."""
        # every LM parameter, looked up afresh (a load with assign=True replaces the Parameter objects)
        versions = [(p.data_ptr(), p._version) for p in self.lm.parameters()]  # moved, loaded or stepped
        if versions != self._versions:
            self.blocks = [_prepare_block(layer) for layer in self.lm.get_decoder().layers]
            head = self.lm.get_output_embeddings()
            self.head, self.head_bias = _right(head.weight), head.bias
            self._versions = versions

    def start(self, cache, length: int, max_length: int) -> None:
        """K/V buffers of ``max_length`` slots filled with the prefill's ``length`` cached positions,
        and the rotary table of those positions."""
        self.keys, self.values = [], []
        for i in range(len(self.blocks)):
            k, v = cache.layers[i].keys, cache.layers[i].values  # (B, H_kv, length, d_h)
            shape = (*k.shape[:2], max_length, k.shape[-1])
            self.keys.append(k.new_zeros(shape))
            self.values.append(v.new_zeros(shape))
            self.keys[-1][:, :, :length] = k
            self.values[-1][:, :, :length] = v
        k = self.keys[0]
        cos, sin = self.rotary(k, torch.arange(max_length, device=k.device)[None])  # (1, L, d_h)
        # rotate_half(x) = cat(-x2, x1) = roll(x, d_h / 2) * [-1 .. -1, 1 .. 1]; the sign goes into sin
        # (a factor of +-1: the products are exactly transformers')
        half = k.shape[-1] // 2
        sign = torch.cat([-torch.ones(half), torch.ones(half)]).to(sin)
        self.cos, self.sin_signed, self.half = cos[0], sin[0] * sign, half

    @torch.no_grad()
    def greedy(self, prefill, mask, cache, ctx, n_new: int, eos: int, pad: int, capacity: int | None = None):
        """Greedy decoding after the prefill, as ReasoningCore.generate's loop does it: rows stop at EOS and
        then emit ``pad`` (masked as keys). prefill (B, P, d) hidden states, mask (B, P) valid prefix;
        ``capacity`` K/V slots (at least P + n_new; a fixed value keeps one compiled shape per batch size).

        Returns the ids and valid flags per step (lists of (B,)), the hidden states of the fed tokens
        (list of (B, 1, d)) and a transformers cache of every fed position for the final pass."""
        b, length = mask.shape
        capacity = length + n_new if capacity is None else capacity
        if capacity < length + n_new:
            raise ValueError(f"K/V capacity {capacity} < prefix {length} + {n_new} new tokens")
        self.start(cache, length, capacity)
        key_mask = torch.zeros(b, capacity, dtype=torch.bool, device=mask.device)
        key_mask[:, :length] = mask
        position = mask.sum(dim=1, keepdim=True) - 1  # (B, 1) position of the last valid token
        done = torch.zeros(b, dtype=torch.bool, device=mask.device)
        h, ids, valid, hidden = prefill[:, -1], [], [], []
        slot = torch.tensor([length - 1], device=mask.device)
        state = (done, position, slot)
        for step in range(n_new):
            # pick a token from h and feed it at once; after the last pick its step is not used
            token, alive, h_next, state = self._advance(h, state, key_mask, ctx, eos, pad)
            ids.append(token)
            valid.append(alive)
            if step == n_new - 1 or bool(state[0].all()):
                break
            hidden.append(h_next[:, None])
            h = h_next
        return ids, valid, hidden, self.cache_until(type(cache), self.lm.config, length + len(hidden))

    def advance(self, h: torch.Tensor, state, key_mask: torch.Tensor, ctx, eos: int, pad: int):
        """One decoding iteration: the greedy token from the final-norm hidden state h (B, d) (``pad`` for
        rows already done), then that token fed through the blocks at the next K/V slot.
        state = (done (B,) bool, position (B, 1) of the last valid token, slot (1,) of the last fed token).
        Returns the token, its valid flag, the new hidden state (B, d) and the new state."""
        done, position, slot = state
        logits = (
            torch.mm(h, self.head) if self.head_bias is None else torch.addmm(self.head_bias, h, self.head)
        )
        if self.softcap is not None:
            logits = torch.tanh(logits / self.softcap) * self.softcap
        token = logits.argmax(dim=-1).masked_fill(done, pad)  # (B,)
        alive = ~done
        slot = slot + 1
        key_mask.index_copy_(1, slot, alive[:, None])  # a padded row's token is no key
        position = position + alive[:, None]  # positions count valid tokens only
        embeds = F.embedding(token, self.embedding.weight)[:, None]
        h_next = self.step(embeds, position, slot, key_mask[:, None, None, :], ctx)[:, 0]
        return token, alive, h_next, (done | (token == eos), position, slot)

    def step(
        self, embeds: torch.Tensor, positions: torch.Tensor, slot: torch.Tensor, key_mask: torch.Tensor, ctx
    ):
        """One token per row: embeds (B, 1, d), positions (B, 1), slot (1,) long, key_mask (B, 1, 1, capacity)
        bool with the new slot set. Writes K/V at ``slot``; returns the final-norm hidden state (B, 1, d)."""
        b = embeds.shape[0]
        h = embeds[:, 0]  # (B, d)
        cos, sin = self.cos[positions], self.sin_signed[positions]  # (B, 1, d_h): broadcast over heads
        for i, blk in enumerate(self.blocks):
            x = _rms_norm(h, blk.norm1)
            qkv = torch.mm(x, blk.qkv) if blk.qkv_bias is None else torch.addmm(blk.qkv_bias, x, blk.qkv)
            n_qk = (blk.heads + blk.kv_heads) * blk.head_dim
            qk = qkv[:, :n_qk].view(b, blk.heads + blk.kv_heads, blk.head_dim)
            qk = qk * cos + qk.roll(self.half, dims=-1) * sin  # rotary on Q and K at once
            self.keys[i].index_copy_(2, slot, qk[:, blk.heads :, None])
            self.values[i].index_copy_(2, slot, qkv[:, n_qk:].view(b, blk.kv_heads, 1, blk.head_dim))
            out = F.scaled_dot_product_attention(
                qk[:, : blk.heads, None],  # (B, H, 1, d_h)
                self.keys[i],
                self.values[i],
                attn_mask=key_mask,
                scale=blk.scaling,
                enable_gqa=blk.heads != blk.kv_heads,
            )
            if blk.o_bias is not None:
                h = h + blk.o_bias
            h = torch.addmm(h, out.view(b, -1), blk.o)
            x = _rms_norm(h, blk.norm2)
            h = torch.addmm(h, blk.act(torch.mm(x, blk.gate)) * torch.mm(x, blk.up), blk.down)
            h = h + blk.cross_gate * self._cross(blk, h, ctx)
        return _rms_norm(h, self.final_norm)[:, None]

    @staticmethod
    def _cross(blk: _Block, h: torch.Tensor, ctx) -> torch.Tensor:
        """CrossAttention.forward for one query per row (model/reasoning.py), on the prepared weights."""
        ca = blk.cross
        b, heads = h.shape[0], ca.heads
        x = F.layer_norm(h, ca.norm.normalized_shape, ca.norm.weight, ca.norm.bias, ca.norm.eps)
        q = torch.addmm(ca.q_proj.bias, x, blk.cross_q).view(b, heads, 1, -1)
        k, v = ctx.kv(blk.layer_idx, ca)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=ctx.key_mask).view(b, -1)
        out = torch.addmm(ca.o_proj.bias, out, blk.cross_o)
        return out if ctx.row_scale is None else out * ctx.row_scale[:, 0]

    def cache_until(self, cache_cls, config, length: int):
        """A transformers cache holding the first ``length`` slots, for the final pass."""
        cache = cache_cls(config=config)
        for i in range(len(self.blocks)):
            cache.update(self.keys[i][:, :, :length], self.values[i][:, :, :length], i)
        return cache
