"""docs/method.md §6: the mixture-of-experts flow-matching action expert.

Input sequence ``H^(0) = [e_s ; x_1 .. x_T]``: the proprio embedding ``e_s = W_s s`` and one token per
step of the noisy action chunk, ``x_i = W_a a_t,i + p_i + MLP(sin(t))``. Each of ``num_layers`` layers
(pre-norm residual blocks) computes

    H += SA(H)                                   self-attention over [e_s ; action tokens]
    H += CA(H, H_vlm) + CA(H, L_action)          both cross-attentions on the same normed H (§6)
    H += MoE(H)                                  top-k of ``num_experts`` SiLU MLPs, softmax gate

and the velocity is a linear read-out of the action tokens.

Flow convention (the paper's, docs/method.md §6): ``t = 0`` is noise and ``t = 1`` is data,
``a_t = (1 - t) a_0 + t a_1`` with ``a_0 ~ N(0, I)``, target velocity ``a_1 - a_0``. Training time:
``t = 1 - s``, ``s ~ Beta(1.5, 1)`` squeezed into ``[time_min, 1]``: the noise level ``s`` has LeRobot's
distribution (pi0 / SmolVLA sample t ~ Beta(1.5, 1) with t = 1 noise), so most samples sit near noise;
``time_sampling="uniform"`` gives ``t ~ U(0, 1)``. Inference integrates ``da/dt = v`` from t = 0 to 1 with
``num_inference_steps`` Euler steps.

Loss: mean squared velocity error over the valid (non-padded) steps. Padded steps are also removed
as keys of the self-attention, so their (fake) targets cannot leak into the valid steps' velocities.

MoE and DistributedDataParallel: with ``moe_dispatch="sparse"`` every expert runs each step on its
routed tokens, an empty (0, d) tensor when it gets none; the empty matmuls put every expert weight in
the autograd graph with an exact-zero gradient, so DDP's reducer sees a gradient for every parameter
without ``find_unused_parameters``. ``moe_dispatch="dense"`` runs every expert on every token and combines
with masked gate weights (same output, static shapes). The load-balancing loss is the Switch
Transformer's ``E * sum_e f_e P_e`` (1 at a uniform routing), averaged over layers.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_gstvla.model.config import ActionExpertConfig


def sinusoidal_embedding(time: Tensor, dim: int, min_period: float, max_period: float) -> Tensor:
    """(B,) flow time -> (B, dim) [sin | cos] features with periods spaced geometrically."""
    fraction = torch.linspace(0.0, 1.0, dim // 2, device=time.device, dtype=torch.float32)
    period = min_period * (max_period / min_period) ** fraction  # (dim/2,)
    angle = 2 * math.pi * time.float()[:, None] / period[None, :]  # (B, dim/2)
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)


class Attention(nn.Module):
    """Multi-head attention; queries from width ``dim``, keys/values from width ``kv_dim``."""

    def __init__(self, dim: int, kv_dim: int, num_heads: int):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"action expert width {dim} is not divisible by num_heads={num_heads}")
        self.num_heads = num_heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(kv_dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def project_memory(self, memory: Tensor) -> tuple[Tensor, Tensor]:
        """(B, L, kv_dim) -> keys, values (B, heads, L, dim/heads); reusable across Euler steps."""
        b, n, _ = memory.shape
        k, v = self.kv(memory).view(b, n, 2, self.num_heads, -1).permute(2, 0, 3, 1, 4)
        return k, v

    def forward(self, x: Tensor, k: Tensor, v: Tensor, key_mask: Tensor | None = None) -> Tensor:
        b, n, d = x.shape
        q = self.q(x).view(b, n, self.num_heads, -1).transpose(1, 2)  # (B, h, N, d/h)
        mask = None if key_mask is None else key_mask[:, None, None, :]  # (B, 1, 1, L) True = attend
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # (B, h, N, d/h)
        return self.out(y.transpose(1, 2).reshape(b, n, d))


def feed_forward(dim: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim, hidden), nn.SiLU(), nn.Linear(hidden, dim))


class MoEFeedForward(nn.Module):
    """Top-k mixture of SiLU MLPs with a learned softmax gate R^d -> R^E (renormalised top-k weights)."""

    def __init__(self, dim: int, hidden: int, num_experts: int, top_k: int, dispatch: str):
        super().__init__()
        if not 1 <= top_k <= num_experts:
            raise ValueError(f"top_k={top_k} must be in [1, num_experts={num_experts}]")
        if dispatch not in ("sparse", "dense"):
            raise ValueError(f"moe_dispatch={dispatch!r}: expected 'sparse' or 'dense'")
        self.top_k, self.dispatch = top_k, dispatch
        self.gate = nn.Linear(dim, num_experts, bias=False)
        self.experts = nn.ModuleList(feed_forward(dim, hidden) for _ in range(num_experts))

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(..., d) -> output (..., d) and the load-balancing loss (scalar)."""
        shape = x.shape
        x = x.reshape(-1, shape[-1])  # (N, d)
        probs = self.gate(x).float().softmax(dim=-1)  # (N, E)
        weight, index = probs.topk(self.top_k, dim=-1)  # (N, k)
        weight = (weight / weight.sum(dim=-1, keepdim=True)).to(x.dtype)
        num_experts = probs.shape[-1]
        flat = index.reshape(-1)  # (N k,) expert of each assignment
        counts = torch.zeros(num_experts, dtype=torch.long, device=x.device).index_add_(
            0, flat, torch.ones_like(flat)
        )  # (E,) assignments per expert (bincount's, with a static shape for torch.compile)
        if self.dispatch == "dense":
            combine = torch.zeros_like(probs, dtype=x.dtype).scatter(1, index, weight)  # (N, E)
            outs = torch.stack([expert(x) for expert in self.experts], dim=1)  # (N, E, d)
            y = torch.einsum("ne,ned->nd", combine, outs)
        else:
            order = flat.argsort(stable=True)
            token = order // self.top_k  # (N k,) token of each assignment, grouped by expert
            groups = x[token].split(counts.tolist())  # E tensors (n_e, d); n_e may be 0
            outs = torch.cat([expert(g) for expert, g in zip(self.experts, groups, strict=True)])  # (N k, d)
            outs = outs * weight.reshape(-1)[order, None]
            y = torch.zeros_like(x).index_add(0, token, outs)
        fraction = counts.float() / index.numel()  # f_e
        balance = num_experts * (fraction * probs.mean(dim=0)).sum()
        return y.reshape(shape), balance


class ActionExpertLayer(nn.Module):
    def __init__(self, cfg: ActionExpertConfig, context_dim: int):
        super().__init__()
        d = cfg.width
        self.norm_self = nn.LayerNorm(d)
        self.self_attn = Attention(d, d, cfg.num_heads)
        self.norm_cross = nn.LayerNorm(d)
        self.cross_vlm = Attention(d, context_dim, cfg.num_heads)
        self.cross_action = Attention(d, context_dim, cfg.num_heads) if cfg.use_action_stream else None
        self.norm_ffn = nn.LayerNorm(d)
        if cfg.use_moe:
            self.ffn = MoEFeedForward(d, cfg.expert_hidden, cfg.num_experts, cfg.top_k, cfg.moe_dispatch)
        else:
            self.ffn = feed_forward(d, cfg.expert_hidden)

    def project_memory(self, context: Tensor, action_tokens: Tensor) -> list[tuple[Tensor, Tensor]]:
        memory = [self.cross_vlm.project_memory(context)]
        if self.cross_action is not None:
            memory.append(self.cross_action.project_memory(action_tokens))
        return memory

    def forward(self, h: Tensor, self_mask: Tensor | None, memory, context_mask: Tensor):
        x = self.norm_self(h)
        k, v = self.self_attn.project_memory(x)
        h = h + self.self_attn(x, k, v, self_mask)
        x = self.norm_cross(h)
        cross = self.cross_vlm(x, *memory[0], context_mask)
        if self.cross_action is not None:
            cross = cross + self.cross_action(x, *memory[1])
        h = h + cross
        if isinstance(self.ffn, MoEFeedForward):
            y, balance = self.ffn(self.norm_ffn(h))
        else:
            y, balance = self.ffn(self.norm_ffn(h)), h.new_zeros(())
        return h + y, balance


class FlowMatchingActionExpert(nn.Module):
    """Velocity field v_theta(a_t, t | e_s, H_vlm, L_action) with its loss and its Euler sampler."""

    def __init__(self, cfg: ActionExpertConfig, action_dim: int, state_dim: int, context_dim: int):
        super().__init__()
        if cfg.time_sampling not in ("beta", "uniform"):
            raise ValueError(f"time_sampling={cfg.time_sampling!r}: expected 'beta' or 'uniform'")
        self.cfg, self.action_dim = cfg, action_dim
        d = cfg.width
        self.state_proj = nn.Linear(state_dim, d)  # e_s
        self.action_in = nn.Linear(action_dim, d)
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.position = nn.Parameter(torch.randn(cfg.chunk_size + 1, d) * 0.02)  # slot 0: e_s
        self.layers = nn.ModuleList(ActionExpertLayer(cfg, context_dim) for _ in range(cfg.num_layers))
        self.norm_out = nn.LayerNorm(d)
        self.action_out = nn.Linear(d, action_dim)

    def project_memory(self, context: Tensor, action_tokens: Tensor) -> list:
        """Per-layer cross-attention keys/values of H_vlm and L_action (computed once per chunk)."""
        return [layer.project_memory(context, action_tokens) for layer in self.layers]

    def velocity(
        self,
        noisy: Tensor,
        time: Tensor,
        state: Tensor,
        memory: list,
        context_mask: Tensor,
        action_mask: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """noisy (B, T, A), time (B,), state (B, S) -> velocity (B, T, A), mean load-balancing loss."""
        b, t, _ = noisy.shape
        if t > self.cfg.chunk_size:
            raise ValueError(
                f"action chunk of {t} steps exceeds ActionExpertConfig.chunk_size={self.cfg.chunk_size}"
            )
        c = self.cfg
        sin = sinusoidal_embedding(time, c.width, c.time_min_period, c.time_max_period)  # float32 (B, d)
        time_emb = self.time_mlp(sin.to(self.position.dtype))  # in the module's dtype (bf16 runs)
        tokens = self.action_in(noisy) + time_emb.to(noisy.dtype)[:, None, :]  # (B, T, d)
        h = (
            torch.cat([self.state_proj(state)[:, None, :], tokens], dim=1) + self.position[: t + 1]
        )  # (B, 1+T, d)
        self_mask = None
        if action_mask is not None:  # (B, T) True = valid step; e_s is always a valid key
            self_mask = torch.cat([action_mask.new_ones(b, 1), action_mask], dim=1)  # (B, 1+T)
        balance = h.new_zeros(())
        for layer, mem in zip(self.layers, memory, strict=True):
            h, layer_balance = layer(h, self_mask, mem, context_mask)
            balance = balance + layer_balance
        return self.action_out(self.norm_out(h[:, 1:])), balance / len(self.layers)

    def sample_time(self, batch: int, device: torch.device) -> Tensor:
        """(B,) training flow times, t = 1 is data (module docstring)."""
        c = self.cfg
        if c.time_sampling == "uniform":
            return torch.rand(batch, device=device)
        beta = torch.distributions.Beta(torch.tensor(c.time_beta_alpha), torch.tensor(c.time_beta_beta))
        noise_level = beta.sample((batch,)) * (1 - c.time_min) + c.time_min  # in [time_min, 1]
        return (1 - noise_level).to(device)

    def loss(
        self,
        actions: Tensor,
        action_is_pad: Tensor,
        state: Tensor,
        context: Tensor,
        context_mask: Tensor,
        action_tokens: Tensor,
        noise: Tensor | None = None,
        time: Tensor | None = None,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Masked conditional flow-matching loss L_flow and {"load_balance", "load_balance_loss"}."""
        b = actions.shape[0]
        noise = torch.randn_like(actions) if noise is None else noise  # a_0 (B, T, A)
        time = self.sample_time(b, actions.device) if time is None else time  # (B,)
        t = time.to(actions.dtype)[:, None, None]
        noisy = (1 - t) * noise + t * actions  # a_t (B, T, A)
        valid = ~action_is_pad  # (B, T)
        memory = self.project_memory(context, action_tokens)
        pred, balance = self.velocity(noisy, time, state, memory, context_mask, valid)
        err = (pred - (actions - noise)).pow(2) * valid[..., None]  # (B, T, A)
        flow = err.sum() / (valid.sum() * self.action_dim).clamp_min(1)
        weight = self.cfg.load_balance_weight if self.cfg.use_moe else 0.0
        return flow, {"load_balance": balance.detach(), "load_balance_loss": weight * balance}

    def velocity_field(self, state: Tensor, context: Tensor, context_mask: Tensor, action_tokens: Tensor):
        """The conditional velocity ``(a_t (B, T, A), t (B,)) -> v (B, T, A)`` of one observation; the
        cross-attention memory is projected once and shared by every call (every Euler step)."""
        memory = self.project_memory(context, action_tokens)

        def field(noisy: Tensor, time: Tensor) -> Tensor:
            return self.velocity(noisy, time, state, memory, context_mask)[0]

        return field

    @torch.no_grad()
    def sample(
        self,
        state: Tensor,
        context: Tensor,
        context_mask: Tensor,
        action_tokens: Tensor,
        noise: Tensor | None = None,
        num_steps: int | None = None,
        integrate=None,
    ) -> Tensor:
        """Euler integration of da/dt = v from noise (t = 0) to actions (t = 1): (B, chunk, A).

        ``integrate(field, noise, num_steps) -> actions`` replaces the plain Euler loop (the policy passes
        a guided integrator for real-time chunking); it must keep this module's time convention."""
        b = state.shape[0]
        steps = self.cfg.num_inference_steps if num_steps is None else num_steps
        shape = (b, self.cfg.chunk_size, self.action_dim)
        if noise is None:
            noise = self.cfg.sample_noise_scale * torch.randn(shape, device=state.device)
        x = noise.to(context.dtype)
        field = self.velocity_field(state, context, context_mask, action_tokens)
        if integrate is not None:
            return integrate(field, x, steps)
        for i in range(steps):
            time = torch.full((b,), i / steps, device=state.device)
            x = x + field(x, time) / steps
        return x
