"""docs/method.md §4-5: the VLM reasoning core with Depth-Aware Chain-of-Thought.

- Projector Psi: Z_tilde = CA(Z_spatial, F_sem) W_proj, ``projector_layers`` pre-norm cross-attention
  layers with residuals (z <- z + CA(LN(z), F_sem)), then W_proj: d_g -> d_vlm.
- Any Hugging Face causal LM (by name or from a config). Each decoder block is wrapped, not copied:
  h <- block(h); h <- h + tanh(g) CA(LN(h), W_raw T_raw), with g zero-initialised, so at initialisation
  the LM computes exactly what it computed before. The raw Gaussian tokens reach every block as the
  ``dacot_context`` keyword, which transformers passes through to the decoder layers.
- LoRA (peft) on every self-attention projection of the LM and on every linear map of Psi, present from
  construction (B = 0, so no effect until trained); stage logic switches roles via ``parameter_roles``.
- Sequence X = [Z_tilde (N_g); instruction (Li, right-padded); e_s (1); DA-CoT (Lc, right-padded, ends
  with EOS); action queries (N_a)]. Padding is masked as keys, positions count valid tokens only, so a
  padded row computes what the unpadded sample computes alone.
- L_CoT = mean over valid CoT tokens of -log p(y_t | y_<t, X) (teacher forcing).
- Inference: greedy DA-CoT generation with a KV cache (each token through model/decoding.py's lean step,
  or the LM's own forward with ``decode="transformers"``), then the last token and the action queries in
  one pass. Ablations: ``use_cot=False`` (no CoT segment, L_CoT = 0); ``thoughts`` drop thoughts from the text.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from peft import LoraConfig, inject_adapter_in_model
from torch import nn
from transformers import AutoConfig, AutoModelForCausalLM, DynamicCache, PreTrainedModel

from lerobot_gstvla.model.config import ReasoningConfig
from lerobot_gstvla.model.decoding import LeanDecoder, require_lean_support
from lerobot_gstvla.model.text import build_tokenizer, decode_cot


class CrossAttention(nn.Module):
    """Pre-norm multi-head cross-attention of x (B, L, dim) to a context (B, N, context_dim)."""

    def __init__(self, dim: int, context_dim: int, heads: int):
        super().__init__()
        if dim % heads:
            raise ValueError(
                f"cross-attention width {dim} is not divisible by heads={heads}; change the heads"
            )
        self.heads = heads
        self.norm = nn.LayerNorm(dim)
        self.q_proj = nn.Linear(dim, dim)
        self.k_proj = nn.Linear(context_dim, dim)
        self.v_proj = nn.Linear(context_dim, dim)
        self.o_proj = nn.Linear(dim, dim)

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        return x.view(b, n, self.heads, d // self.heads).transpose(1, 2)  # (B, H, n, d_h)

    def context_kv(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self._split(self.k_proj(context)), self._split(self.v_proj(context))  # 2 x (B, H, N, d_h)

    def forward(self, x: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor], key_mask=None, row_scale=None):
        """key_mask (B, 1, 1, N) bool or None (all valid); row_scale (B, 1, 1) zeroes rows with no valid key."""
        q = self._split(self.q_proj(self.norm(x)))  # (B, H, L, d_h)
        out = F.scaled_dot_product_attention(q, kv[0], kv[1], attn_mask=key_mask)  # (B, H, L, d_h)
        out = self.o_proj(out.transpose(1, 2).flatten(2))  # (B, L, dim)
        return out if row_scale is None else out * row_scale


class SpatialProjector(nn.Module):
    """Psi: pooled spatial tokens re-attend to the semantic patch features, then W_proj to the LM width."""

    def __init__(self, token_dim: int, semantic_dim: int, out_dim: int, layers: int, heads: int):
        super().__init__()
        self.layers = nn.ModuleList(CrossAttention(token_dim, semantic_dim, heads) for _ in range(layers))
        self.proj = nn.Linear(token_dim, out_dim)  # W_proj

    def forward(self, pooled: torch.Tensor, semantic: torch.Tensor) -> torch.Tensor:
        z = pooled  # (B, N_g, d_g)
        for layer in self.layers:
            z = z + layer(z, layer.context_kv(semantic))  # semantic (B, N_p, C)
        return self.proj(z)  # (B, N_g, d_vlm)


def all_true(mask: torch.Tensor) -> bool:
    """Whether every entry of ``mask`` is True: eager calls then skip masking work. Always False under
    torch.compile (``loss.compile``), whose graph keeps the masked path, which computes the same, instead
    of breaking on a data-dependent branch."""
    return not torch.compiler.is_compiling() and bool(mask.all())


class DaCoTContext:
    """The raw Gaussian tokens at the LM width, shared by every block; caches each block's K/V so a
    generation step does not re-project the N_p tokens."""

    def __init__(self, tokens: torch.Tensor, mask: torch.Tensor):
        self.tokens = tokens  # (B, N_p, d_vlm)
        self.key_mask, self.row_scale = None, None  # all valid: no masking work per block
        if not all_true(mask):
            any_valid = mask.any(dim=1)  # (B,); a sample with no valid token gets a zero update
            self.key_mask = (mask | ~any_valid[:, None])[:, None, None, :]  # (B, 1, 1, N_p)
            if not all_true(any_valid):
                self.row_scale = any_valid[:, None, None].to(tokens.dtype)  # (B, 1, 1)
        self._kv: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    def kv(self, layer_idx: int, attn: CrossAttention) -> tuple[torch.Tensor, torch.Tensor]:
        if layer_idx not in self._kv:
            self._kv[layer_idx] = attn.context_kv(self.tokens)
        return self._kv[layer_idx]


class DaCoTDecoderLayer(nn.Module):
    """An upstream decoder block followed by the gated DA-CoT cross-attention sublayer."""

    def __init__(self, block: nn.Module, layer_idx: int, dim: int, heads: int, gate_init: float):
        super().__init__()
        self.block = block
        self.layer_idx = layer_idx
        self.cross_attn = CrossAttention(dim, dim, heads)
        self.gate = nn.Parameter(torch.tensor(float(gate_init)))
        if hasattr(block, "attention_type"):  # read by the upstream model to pick the layer's mask
            self.attention_type = block.attention_type

    def forward(self, hidden_states, *args, dacot_context: DaCoTContext | None = None, **kwargs):
        if dacot_context is None:
            raise ValueError("DaCoTDecoderLayer needs dacot_context=DaCoTContext(...) in the LM call")
        out = self.block(hidden_states, *args, **kwargs)
        h = out[0] if isinstance(out, tuple) else out  # (B, L, d_vlm)
        h = self.dacot(h, dacot_context)
        return (h, *out[1:]) if isinstance(out, tuple) else h

    def dacot(self, h: torch.Tensor, ctx: DaCoTContext) -> torch.Tensor:
        """The gated sublayer: h + tanh(g) CA(LN(h), W_raw T_raw)."""
        kv = ctx.kv(self.layer_idx, self.cross_attn)
        return h + torch.tanh(self.gate) * self.cross_attn(h, kv, ctx.key_mask, ctx.row_scale)


def build_language_model(cfg: ReasoningConfig) -> PreTrainedModel:
    """The causal LM in float32: from ``cfg.lm_config`` (random weights) or ``cfg.lm_name`` (pretrained)."""
    if cfg.lm_config is not None:
        values = dict(cfg.lm_config)
        model_type = values.pop("model_type", None)
        if model_type is None:
            raise ValueError(
                "reasoning.lm_config needs a 'model_type' entry, e.g. {'model_type': 'qwen2', ...}"
            )
        return AutoModelForCausalLM.from_config(
            AutoConfig.for_model(model_type, **values), dtype=torch.float32
        )
    if cfg.lm_name is None:
        raise ValueError("set reasoning.lm_name (Hub id or folder) or reasoning.lm_config (a config dict)")
    return AutoModelForCausalLM.from_pretrained(cfg.lm_name, dtype=torch.float32)


@dataclass(kw_only=True)
class ReasoningInputs:
    """What the reasoning core reads, built by keyword: ``ReasoningInputs(pooled=..., semantic=..., ...)``."""

    pooled: torch.Tensor  # (B, N_g, d_g) Z_spatial, the pooled Gaussian tokens (Psi's queries)
    semantic: torch.Tensor  # (B, N_p, C) F_sem, the frozen patch features (Psi's context)
    raw_tokens: torch.Tensor  # (B, N_p, d_g) T_raw, raw Gaussian tokens (DA-CoT cross-attention context)
    raw_mask: torch.Tensor  # (B, N_p) bool, valid raw tokens
    instruction_ids: torch.Tensor  # (B, Li) long, right-padded
    instruction_mask: torch.Tensor  # (B, Li) bool
    state: torch.Tensor  # (B, S) normalised proprioception (e_s)
    cot_ids: torch.Tensor | None = None  # (B, Lc) DA-CoT targets, right-padded, EOS last (forward only)
    cot_mask: torch.Tensor | None = None  # (B, Lc) bool; None: every cot_ids token is valid


@dataclass
class ReasoningOutput:
    cot_loss: torch.Tensor | None  # scalar L_CoT (0 without CoT; None from generate)
    hidden: torch.Tensor  # (B, L, d_vlm) H_vlm, final-norm LM hidden states
    hidden_mask: torch.Tensor  # (B, L) bool, valid positions of H_vlm
    action_tokens: torch.Tensor  # (B, N_a, d_vlm) L_action
    cot_nll: torch.Tensor | None = None  # (B, Lc) per-token negative log-likelihood, 0 at padding
    cot_ids: torch.Tensor | None = None  # (B, Lg) generated ids (pad after EOS)
    cot_mask: torch.Tensor | None = None  # (B, Lg) bool
    cot_text: list[str] | None = None


class ReasoningCore(nn.Module):
    """Psi + LM with DA-CoT cross-attention + LoRA; see the module docstring for the sequence."""

    def __init__(
        self, cfg: ReasoningConfig, token_dim: int, semantic_dim: int, state_dim: int, tokenizer=None
    ):
        super().__init__()
        self.cfg = cfg
        self.tokenizer = tokenizer if tokenizer is not None else build_tokenizer(cfg)
        self.lm = build_language_model(cfg)
        d = self.lm.get_input_embeddings().embedding_dim
        self.hidden_size = d
        vocab = self.lm.get_input_embeddings().num_embeddings
        if len(self.tokenizer) > vocab:
            raise ValueError(
                f"tokenizer has {len(self.tokenizer)} tokens but the LM vocab_size is {vocab}; "
                "raise reasoning.lm_config['vocab_size'] or pick a matching reasoning.tokenizer"
            )
        layers = getattr(self.lm.get_decoder(), "layers", None)
        if not isinstance(layers, nn.ModuleList):
            name = type(self.lm).__name__
            raise ValueError(f"{name} has no decoder .layers ModuleList; this LM family is unsupported")
        for i, block in enumerate(layers):
            layers[i] = DaCoTDecoderLayer(block, i, d, cfg.cot_cross_attn_heads, cfg.cot_gate_init)
        if cfg.decode != "transformers":
            require_lean_support(self.lm, cfg.decode)
        self.projector = SpatialProjector(
            token_dim, semantic_dim, d, cfg.projector_layers, cfg.projector_heads
        )
        self.raw_proj = nn.Linear(token_dim, d)  # T_raw (d_g) -> LM width, shared by all blocks
        self.state_proj = nn.Linear(state_dim, d)  # e_s
        std = getattr(self.lm.config, "initializer_range", 0.02)  # the LM's own embedding init scale
        self.action_queries = nn.Parameter(torch.randn(cfg.num_action_queries, d) * std)  # (N_a, d_vlm)
        self._inject_lora()
        for p in self.parameters():  # a defined start; the policy's stage logic sets requires_grad
            p.requires_grad_(True)

    @property
    def decoder(self) -> nn.Module:
        """The LM's base model (embeddings, wrapped blocks, final norm); not registered twice."""
        return self.lm.get_decoder()

    # ---- LoRA and parameter groups --------------------------------------------------------------------

    def lora_target_names(self) -> tuple[list[str], list[str]]:
        """Names (relative to self.lm and self.projector) of the linear maps that carry LoRA adapters."""
        lm = [n for n, m in self.lm.named_modules() if isinstance(m, nn.Linear) and ".self_attn." in f".{n}"]
        psi = [n for n, m in self.projector.named_modules() if isinstance(m, nn.Linear)]
        if not lm:
            raise ValueError(
                f"no self_attn linear layers found in {type(self.lm).__name__}; cannot place LoRA"
            )
        return lm, psi

    def _inject_lora(self) -> None:
        lm_targets, psi_targets = self.lora_target_names()
        for module, targets in ((self.lm, lm_targets), (self.projector, psi_targets)):
            lora = LoraConfig(
                r=self.cfg.lora_r,
                lora_alpha=self.cfg.lora_alpha,
                lora_dropout=self.cfg.lora_dropout,
                target_modules=targets,
                bias="none",
            )
            inject_adapter_in_model(lora, module)

    def parameter_roles(self) -> dict[str, str]:
        """Role of every parameter (name relative to this module), as the stage table of docs/design.md
        names them: ``lm_lora`` / ``projector_lora`` (the adapters), ``cot_cross_attention`` (per-block
        sublayers, gates, W_raw), ``projector_base`` (Psi without adapters), ``lm_base`` (LM weights
        without adapters), ``embeddings`` (state projection e_s, action queries)."""
        roles = {}
        for name, _ in self.named_parameters():
            if "lora_" in name:
                role = "projector_lora" if name.startswith("projector.") else "lm_lora"
            elif name.startswith("projector."):
                role = "projector_base"
            elif name.startswith("raw_proj.") or ".cross_attn." in name or name.endswith(".gate"):
                role = "cot_cross_attention"
            elif name.startswith("lm."):
                role = "lm_base"
            else:
                role = "embeddings"
            roles[name] = role
        return roles

    # ---- pieces of the sequence -----------------------------------------------------------------------

    def embed_ids(self, ids: torch.Tensor) -> torch.Tensor:
        return self.lm.get_input_embeddings()(ids)  # (B, L) -> (B, L, d_vlm)

    def logits(self, hidden: torch.Tensor) -> torch.Tensor:
        logits = self.lm.get_output_embeddings()(hidden)  # (B, L, V)
        cap = getattr(self.lm.config, "final_logit_softcapping", None)
        return logits if cap is None else torch.tanh(logits / cap) * cap

    def _context(self, raw_tokens: torch.Tensor, raw_mask: torch.Tensor) -> DaCoTContext:
        return DaCoTContext(self.raw_proj(raw_tokens), raw_mask.bool())  # (B, N_p, d_vlm), (B, N_p)

    def _prefix(self, x: ReasoningInputs):
        z = self.projector(x.pooled, x.semantic)  # (B, N_g, d_vlm) Z_tilde
        words = self.embed_ids(x.instruction_ids)  # (B, Li, d_vlm)
        e_s = self.state_proj(x.state)[:, None]  # (B, 1, d_vlm)
        b = z.shape[0]
        ones = torch.ones(b, z.shape[1], dtype=torch.bool, device=z.device)
        last = torch.ones(b, 1, dtype=torch.bool, device=z.device)
        mask = torch.cat([ones, x.instruction_mask.bool(), last], dim=1)  # (B, N_g + Li + 1)
        return torch.cat([z, words, e_s], dim=1), mask

    def _queries(self, batch: int) -> torch.Tensor:
        return self.action_queries[None].expand(batch, -1, -1)  # (B, N_a, d_vlm)

    def _run(self, embeds, full_mask, ctx: DaCoTContext, cache: DynamicCache | None = None) -> torch.Tensor:
        """embeds (B, L, d) are the newest L tokens; full_mask (B, P + L) covers the cached past and them."""
        positions = (full_mask.long().cumsum(dim=1) - 1).clamp(min=0)[:, -embeds.shape[1] :]  # (B, L)
        out = self.decoder(
            inputs_embeds=embeds,
            attention_mask=None if all_true(full_mask) else full_mask.long(),  # None: plain causal
            position_ids=positions,
            past_key_values=cache,
            use_cache=cache is not None,
            dacot_context=ctx,
        )
        return out.last_hidden_state  # (B, L, d_vlm)

    # ---- training forward -----------------------------------------------------------------------------

    def forward(self, x: ReasoningInputs) -> ReasoningOutput:
        """Teacher forcing: H_vlm, L_action and, with ``x.cot_ids``, L_CoT."""
        cot_ids, cot_mask = x.cot_ids, x.cot_mask
        if cot_ids is not None and not self.cfg.use_cot:
            raise ValueError(
                "reasoning.use_cot is False (no-DA-CoT ablation) but cot_ids were given; drop them"
            )
        ctx = self._context(x.raw_tokens, x.raw_mask)
        prefix, prefix_mask = self._prefix(x)
        b, p = prefix_mask.shape
        parts, masks = [prefix], [prefix_mask]
        if cot_ids is not None:
            cot_mask = torch.ones_like(cot_ids, dtype=torch.bool) if cot_mask is None else cot_mask.bool()
            parts.append(self.embed_ids(cot_ids))  # (B, Lc, d_vlm)
            masks.append(cot_mask)
        parts.append(self._queries(b))
        masks.append(torch.ones(b, self.cfg.num_action_queries, dtype=torch.bool, device=prefix.device))
        mask = torch.cat(masks, dim=1)  # (B, L)
        hidden = self._run(torch.cat(parts, dim=1), mask, ctx)  # (B, L, d_vlm)
        action_tokens = hidden[:, -self.cfg.num_action_queries :]
        if cot_ids is None:
            return ReasoningOutput(hidden.new_zeros(()), hidden, mask, action_tokens)
        lc = cot_ids.shape[1]
        logits = self.logits(hidden[:, p - 1 : p - 1 + lc])  # position t-1 predicts CoT token t; (B, Lc, V)
        nll = F.cross_entropy(logits.flatten(0, 1).float(), cot_ids.flatten(), reduction="none").view(b, lc)
        nll = nll * cot_mask  # (B, Lc)
        loss = nll.sum() / cot_mask.sum().clamp(min=1)
        return ReasoningOutput(loss, hidden, mask, action_tokens, cot_nll=nll)

    # ---- inference ------------------------------------------------------------------------------------

    def lean_decoder(self) -> LeanDecoder:
        """The lean decode step (model/decoding.py), built once per mode; its merged weights follow the
        parameters. Not a submodule: it holds no weights of its own, only copies derived from the LM's."""
        compiled = self.cfg.decode == "compiled"
        lean = self.__dict__.get("_lean")
        if lean is None or lean.compiled != compiled:
            lean = self.__dict__["_lean"] = LeanDecoder(self.lm, compiled=compiled)
        lean.refresh()
        return lean

    @torch.no_grad()
    def generate(
        self, x: ReasoningInputs, max_new_tokens: int | None = None, use_cache: bool = True
    ) -> ReasoningOutput:
        """Greedy DA-CoT (stops per sample at EOS), then the action queries in one more pass."""
        if x.cot_ids is not None:
            raise ValueError(
                "generate decodes the DA-CoT itself: cot_ids are the targets of the teacher-forced "
                "forward; leave them None"
            )
        ctx = self._context(x.raw_tokens, x.raw_mask)
        seq, mask = self._prefix(x)
        b, device = seq.shape[0], seq.device
        n_new = self.cfg.max_cot_tokens if max_new_tokens is None else max_new_tokens
        queries = self._queries(b)
        q_mask = torch.ones(b, self.cfg.num_action_queries, dtype=torch.bool, device=device)
        empty = torch.zeros(b, 0, dtype=torch.long, device=device)
        if not self.cfg.use_cot or n_new == 0:
            mask = torch.cat([mask, q_mask], dim=1)
            hidden = self._run(torch.cat([seq, queries], dim=1), mask, ctx)
            return ReasoningOutput(
                None, hidden, mask, hidden[:, -queries.shape[1] :], None, empty, empty.bool(), [""] * b
            )
        cache = DynamicCache(config=self.lm.config) if use_cache else None
        eos, pad = self.tokenizer.eos_token_id, self.tokenizer.pad_token_id
        pieces = [self._run(seq, mask, ctx, cache)]  # hidden states, (B, P, d_vlm) first
        if use_cache and self.cfg.decode != "transformers":  # model/decoding.py
            # compiled: a fixed K/V capacity (the longest instruction), one compiled shape per batch size
            fixed = mask.shape[1] - x.instruction_ids.shape[1] + self.cfg.max_instruction_tokens + n_new
            capacity = fixed if self.cfg.decode == "compiled" else None
            ids, valid, steps, cache = self.lean_decoder().greedy(
                pieces[0], mask, cache, ctx, n_new, eos, pad, capacity
            )
            pieces += steps
            mask = torch.cat([mask, torch.stack(valid[:-1], dim=1)], dim=1) if len(valid) > 1 else mask
        else:
            ids, valid = [], []
            done = torch.zeros(b, dtype=torch.bool, device=device)
            for step in range(n_new):
                token = self.logits(pieces[-1][:, -1]).argmax(dim=-1)  # (B,)
                alive = ~done
                token = torch.where(alive, token, torch.full_like(token, pad))
                ids.append(token)
                valid.append(alive)
                done = done | (token == eos)
                if bool(done.all()) or step == n_new - 1:
                    break
                new, mask = self.embed_ids(token)[:, None], torch.cat([mask, alive[:, None]], dim=1)
                seq = torch.cat([seq, new], dim=1)
                pieces.append(
                    self._run(new, mask, ctx, cache) if use_cache else self._run(seq, mask, ctx)[:, -1:]
                )
        # The last generated token and the N_a action queries in one pass.
        final = torch.cat([self.embed_ids(ids[-1])[:, None], queries], dim=1)  # (B, 1 + N_a, d_vlm)
        mask = torch.cat([mask, valid[-1][:, None], q_mask], dim=1)  # (B, L)
        if use_cache:
            pieces.append(self._run(final, mask, ctx, cache))
            hidden = torch.cat(pieces, dim=1)
        else:
            hidden = self._run(torch.cat([seq, final], dim=1), mask, ctx)
        cot_ids, cot_mask = torch.stack(ids, dim=1), torch.stack(valid, dim=1)  # (B, Lg)
        return ReasoningOutput(
            None,
            hidden,
            mask,
            hidden[:, -queries.shape[1] :],
            None,
            cot_ids,
            cot_mask,
            decode_cot(self.tokenizer, cot_ids, cot_mask),
        )
