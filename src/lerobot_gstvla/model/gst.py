"""Gaussian Spatial Tokenizer, GST (docs/method.md §2).

From frozen patch features F_sem (B, N_p, C), metric depth D (B, 1, H, W) and intrinsics K:
1. back-project D with K and average each patch's valid points into an anchor p_k;
2. f_theta: MLP [C, 768, 512, 7] with GELU -> [mu_k (3), sigma_k (3), alpha_hat_k (1)];
   centroid c_k = p_k + mu_k (mu softly bounded by ``max_offset``), covariance diag(exp(2 sigma_k));
   opacity alpha_k = sigmoid(f_exp([F_k; pool2(F)_k; pool4(F)_k])) from the multi-scale pyramid
   (the 7th output alpha_hat is unused by the paper's text; it is kept so f_theta has its 7 outputs);
3. PPE(c_k) = [sin(2^l pi c_k), cos(2^l pi c_k)], l = 0..L-1 (6L dims);
4. raw token [F_k; PPE(c_k); sigma_k; alpha_k] -> W_tok -> d_g; T_raw is kept;
5. attention pooling with N_g learned queries: Z = softmax(Q K^T / sqrt(d)) V.

Patches with no valid depth pixel are invalid: they are excluded from pooling and rendering and
their tokens are zero. Every ablation of the paper's GST tables is a field of ``GSTConfig``; beyond them,
``token_type="rgb"`` reads no depth at all (every patch's features and a learned 2D position, no
L_depth): the same model without depth.

Several cameras (beyond the paper, docs/method.md §9): each camera's patches are lifted with its own
depth and K into Gaussians in its own frame (the field, which L_depth renders per camera); with the
cameras' poses their centroids are moved into the first camera's frame before the Fourier code, and
each camera's tokens carry a learned camera embedding. Pooling runs over the union of all cameras'
tokens, and T_raw is that union.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from lerobot_gstvla.model.config import GSTConfig
from lerobot_gstvla.model.geometry import backproject, patch_anchors, patch_normals, transform_points

TOKEN_TYPES = ("gaussian", "dense_depth", "surface_normal", "point", "rgb")
# Side of the square grid of depth bins per patch in the dense-depth token ablation.
DENSE_DEPTH_BINS = 4


class GaussianField(NamedTuple):
    """One 3D Gaussian per patch, in its camera's frame (with several cameras the rows are (frame,
    camera) pairs, B x V of them, camera-minor)."""

    means: torch.Tensor  # (B, N_p, 3) centroids c_k, metres
    log_scales: torch.Tensor  # (B, N_p, 3) sigma_k, std = exp(sigma_k)
    opacities: torch.Tensor  # (B, N_p) alpha_k in (0, 1)
    valid: torch.Tensor  # (B, N_p) bool


class GSTOutput(NamedTuple):
    raw_tokens: torch.Tensor  # (B, V N_p, d_g) T_raw, the cameras' tokens one after the other
    raw_mask: torch.Tensor  # (B, V N_p) bool, valid raw tokens
    pooled: torch.Tensor  # (B, N_g, d_g) Z_spatial
    pool_attention: torch.Tensor | None  # (B, N_g, V N_p) pooling weights (None for average pooling)
    field: GaussianField | None  # (B V, N_p) per camera, own frames; None for token types without Gaussians
    positions: torch.Tensor | None = None  # (B, V N_p, 3) what the position code encodes, reference frame


def fourier_encode(x: torch.Tensor, octaves: int) -> torch.Tensor:
    """PPE(x) = [sin(2^l pi x), cos(2^l pi x)] for l = 0..octaves-1: (..., D) -> (..., 2 * octaves * D).

    Layout: all sines (octave-major, then coordinate), then all cosines.
    """
    freqs = math.pi * 2.0 ** torch.arange(octaves, device=x.device, dtype=x.dtype)  # (L,)
    angles = (x[..., None, :] * freqs[:, None]).flatten(-2)  # (..., L * D)
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


def mlp(widths: list[int]) -> nn.Sequential:
    """Linear layers with GELU between them (none after the last)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < len(widths) - 2:
            layers.append(nn.GELU())
    return nn.Sequential(*layers)


def multiscale_pyramid(
    features: torch.Tensor, grid: tuple[int, int], scales: tuple[int, ...]
) -> torch.Tensor:
    """MIP(F)_k: each patch's feature concatenated with its s x s average-pooled neighbourhood
    (the block of the s-times coarser grid that contains it), for every scale s.

    features (B, N_p, C) -> (B, N_p, len(scales) * C).
    """
    B, N, C = features.shape
    gh, gw = grid
    fmap = features.transpose(1, 2).reshape(B, C, gh, gw)
    levels = []
    for s in scales:
        pooled = F.avg_pool2d(fmap, s, s, ceil_mode=True, count_include_pad=False) if s > 1 else fmap
        up = pooled.repeat_interleave(s, dim=2).repeat_interleave(s, dim=3)[:, :, :gh, :gw]
        levels.append(up.flatten(2).transpose(1, 2))
    return torch.cat(levels, dim=-1)


def split_linear(linear: nn.Linear, *parts: torch.Tensor) -> torch.Tensor:
    """``linear(torch.cat(parts, dim=-1))`` as a sum of products with the weight's column blocks: no
    concatenated copy, and a constant part (the frozen features) gets no input gradient computed for it."""
    widths = [p.shape[-1] for p in parts]
    blocks = linear.weight.split(widths, dim=1)  # (out, width) per part
    out = F.linear(parts[0], blocks[0], linear.bias)
    for part, weight in zip(parts[1:], blocks[1:], strict=True):
        out = out + F.linear(part, weight)
    return out  # (..., out)


def pyramid_linear(
    features: torch.Tensor, grid: tuple[int, int], scales: tuple[int, ...], linear: nn.Linear
) -> torch.Tensor:
    """``linear(multiscale_pyramid(features, grid, scales))`` without the pyramid: each level's block of
    the weight multiplies that level's coarse grid, and the product is repeated over the patches of each
    block, which all share the block's pooled feature. The same map, with 1 + 1/4 + 1/16 of the first
    level's products instead of 3 and no (B, N_p, 3C) copy.

    features (B, N_p, C) -> (B, N_p, out).
    """
    B, N, C = features.shape
    gh, gw = grid
    fmap = features.transpose(1, 2).reshape(B, C, gh, gw)
    out = linear.bias
    for s, weight in zip(scales, linear.weight.split(C, dim=1), strict=True):  # weight (out, C)
        if s == 1:
            out = out + features @ weight.t()  # (B, N_p, out)
            continue
        pooled = F.avg_pool2d(fmap, s, s, ceil_mode=True, count_include_pad=False)  # (B, C, gh/s, gw/s)
        y = torch.einsum("bchw,oc->bohw", pooled, weight)  # (B, out, gh/s, gw/s)
        up = y.repeat_interleave(s, dim=2).repeat_interleave(s, dim=3)[:, :, :gh, :gw]  # (B, out, gh, gw)
        out = out + up.flatten(2).transpose(1, 2)
    return out


def masked_softmax(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Softmax over the last dim restricted to ``mask``; rows with no valid entry give zeros."""
    logits = logits.masked_fill(~mask, float("-inf"))
    weights = torch.softmax(logits, dim=-1)
    return torch.nan_to_num(weights, nan=0.0)


class AttentionPooling(nn.Module):
    """N_g learned queries attend to the raw tokens: Z = softmax(Q (W_k T)^T / sqrt(d_h)) W_v T."""

    def __init__(self, dim: int, num_queries: int, num_heads: int):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"token_dim {dim} is not divisible by pool_heads {num_heads}")
        self.num_heads = num_heads
        self.queries = nn.Parameter(torch.randn(num_queries, dim) / math.sqrt(dim))
        self.key = nn.Linear(dim, dim)
        self.value = nn.Linear(dim, dim)

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, N, D = tokens.shape
        h, dh = self.num_heads, D // self.num_heads
        q = self.queries.view(1, -1, h, dh).transpose(1, 2)  # (1, h, N_g, dh)
        k = self.key(tokens).view(B, N, h, dh).transpose(1, 2)  # (B, h, N_p, dh)
        v = self.value(tokens).view(B, N, h, dh).transpose(1, 2)
        attn = masked_softmax(
            q @ k.transpose(-1, -2) / math.sqrt(dh), mask[:, None, None, :]
        )  # (B, h, N_g, N_p)
        pooled = (attn @ v).transpose(1, 2).reshape(B, -1, D)  # (B, N_g, d_g)
        return pooled, attn.mean(dim=1)


def average_pooling(tokens: torch.Tensor, mask: torch.Tensor, num_queries: int) -> torch.Tensor:
    """Ablation: N_g tokens, each the mean of a contiguous group of valid raw tokens."""
    w = mask.to(tokens.dtype)[:, None]  # (B, 1, N_p)
    summed = F.adaptive_avg_pool1d(tokens.transpose(1, 2) * w, num_queries)  # (B, d_g, N_g)
    count = F.adaptive_avg_pool1d(w, num_queries)
    return (summed / count.clamp_min(1e-6)).transpose(1, 2)


class GaussianSpatialTokenizer(nn.Module):
    """docs/method.md §2. ``feature_dim`` (C), ``grid`` (gh, gw) and ``patch_size`` come from the
    semantic encoder."""

    def __init__(
        self, cfg: GSTConfig, feature_dim: int, grid: tuple[int, int], patch_size: int, num_cameras: int = 1
    ):
        super().__init__()
        if cfg.token_type not in TOKEN_TYPES:
            raise ValueError(f"gst.token_type={cfg.token_type!r}; expected one of {TOKEN_TYPES}")
        if cfg.position_encoding not in ("fourier3d", "learned2d"):
            raise ValueError(
                f"gst.position_encoding={cfg.position_encoding!r}; expected fourier3d or learned2d"
            )
        if cfg.pooling not in ("attention", "average"):
            raise ValueError(f"gst.pooling={cfg.pooling!r}; expected attention or average")
        self.cfg, self.grid, self.patch_size = cfg, tuple(grid), patch_size
        self.num_cameras = num_cameras
        num_patches = grid[0] * grid[1]
        pe_dim = 6 * cfg.fourier_octaves
        self.has_gaussians = cfg.token_type == "gaussian"
        if self.has_gaussians:
            self.param_head = mlp([feature_dim, *cfg.mlp_hidden, 7])  # f_theta -> [mu, sigma, alpha_hat]
        if self.has_gaussians and cfg.learn_opacity:  # absent in the alpha = 1 ablation (no unused weights)
            self.opacity_head = mlp([len(cfg.pyramid_scales) * feature_dim, cfg.opacity_hidden, 1])  # f_exp
        if cfg.position_encoding == "learned2d" or cfg.token_type == "rgb":
            self.pos_embed = nn.Parameter(torch.randn(num_patches, pe_dim) * 0.02)
        extra = {
            "gaussian": pe_dim + 3 + 1,  # PPE(c), sigma, alpha
            "point": pe_dim,  # PPE(p) only
            "surface_normal": pe_dim + 3,  # PPE(p), normal
            "dense_depth": DENSE_DEPTH_BINS**2,  # log-depth bins of the patch, no 3D position
            "rgb": pe_dim,  # a learned 2D position only: no depth at all
        }[cfg.token_type]
        self.token_proj = nn.Linear(feature_dim + extra, cfg.token_dim)  # W_tok
        if cfg.pooling == "attention":
            self.pool = AttentionPooling(cfg.token_dim, cfg.num_queries, cfg.pool_heads)
        if num_cameras > 1:  # which camera a token comes from (a one-camera model has no such weight)
            self.camera_embed = nn.Parameter(torch.randn(num_cameras, cfg.token_dim) * 0.02)

    def position_code(self, positions: torch.Tensor) -> torch.Tensor:
        if self.cfg.position_encoding == "learned2d":
            return self.pos_embed.expand(positions.shape[0], -1, -1)
        return fourier_encode(positions, self.cfg.fourier_octaves)

    def gaussians(self, features: torch.Tensor, anchors: torch.Tensor, valid: torch.Tensor) -> GaussianField:
        """Per-patch Gaussian parameters from f_theta, f_exp and the anchors."""
        cfg = self.cfg
        params = self.param_head(features)  # (B, N_p, 7)
        mu = params[..., :3] if cfg.learn_offset else torch.zeros_like(params[..., :3])
        if cfg.max_offset is not None:
            mu = cfg.max_offset * torch.tanh(mu / cfg.max_offset)  # |mu| < max_offset per axis
        sigma = params[..., 3:6]
        if cfg.isotropic:
            sigma = sigma.mean(dim=-1, keepdim=True).expand_as(sigma)
        sigma = sigma.clamp(cfg.log_scale_min, cfg.log_scale_max)
        if cfg.learn_opacity:
            first, rest = self.opacity_head[0], self.opacity_head[1:]  # f_exp on the pyramid MIP(F)
            hidden = pyramid_linear(features, self.grid, cfg.pyramid_scales, first)  # (B, N_p, hidden)
            alpha = torch.sigmoid(rest(hidden)[..., 0])
        else:
            alpha = torch.ones_like(params[..., 6])
        means = (anchors + mu) * valid[..., None]
        return GaussianField(means, sigma, alpha * valid, valid)

    def forward(
        self,
        features: torch.Tensor,
        depth: torch.Tensor,
        K: torch.Tensor,
        poses: torch.Tensor | None = None,
    ) -> GSTOutput:
        """features (B V, N_p, C); depth (B V, 1, H, W) metres; K (B V, 3, 3) of the depth images, the
        rows of each frame's V = ``num_cameras`` cameras one after the other; poses (B, V, 4, 4) each
        camera's reference_from_camera (the first camera's frame), None: every camera in its own frame."""
        BV, N, _ = features.shape
        V = self.num_cameras
        if self.grid[0] * self.grid[1] != N:
            raise ValueError(f"got {N} patch features for a {self.grid[0]}x{self.grid[1]} grid")
        if BV % V:
            raise ValueError(f"{BV} views are not a whole number of frames of {V} cameras")
        if poses is not None and tuple(poses.shape) != (BV // V, V, 4, 4):
            raise ValueError(f"poses {tuple(poses.shape)}; expected ({BV // V}, {V}, 4, 4)")
        points, pix_valid = backproject(depth, K)  # (BV, H, W, 3), (BV, H, W)
        anchors, valid, _ = patch_anchors(points, pix_valid, self.patch_size)  # (BV, N_p, 3), (BV, N_p)
        T = None if poses is None else poses.reshape(BV, 4, 4).to(anchors.dtype)

        def to_reference(p: torch.Tensor) -> torch.Tensor:  # camera-frame points -> reference frame
            return p if T is None else transform_points(p, T) * valid[..., None]

        field = positions = None
        t = self.cfg.token_type
        if t == "gaussian":
            field = self.gaussians(features, anchors, valid)
            positions = to_reference(field.means)
            extra = [self.position_code(positions), field.log_scales, field.opacities[..., None]]
        elif t == "point":
            positions = to_reference(anchors)
            extra = [self.position_code(positions)]
        elif t == "surface_normal":
            normals, normal_valid = patch_normals(points, pix_valid, self.patch_size)
            valid = valid & normal_valid
            positions = to_reference(anchors)
            if T is not None:
                normals = normals @ T[:, :3, :3].transpose(1, 2)
            extra = [self.position_code(positions), normals]
        elif t == "dense_depth":
            extra = [self.depth_bins(depth, pix_valid)]
        else:  # rgb: the image features of every patch and where it is in the image, the depth unread
            valid = torch.ones_like(valid)
            extra = [self.pos_embed.expand(BV, -1, -1)]
        # Geometry (anchors, means, Fourier codes) stays float32; tokens take the features' dtype (bf16 runs).
        extra = torch.cat([e.to(features.dtype) for e in extra], dim=-1)  # (BV, N_p, extra)
        # W_tok [F_k; extra_k]: (BV, N_p, d_g)
        raw = split_linear(self.token_proj, features, extra)
        if V > 1:  # each camera's tokens carry its embedding
            raw = raw + self.camera_embed.to(raw.dtype).repeat(BV // V, 1)[:, None]
        raw = raw * valid[..., None]
        if V > 1:  # one token set per frame: the cameras' tokens one after the other
            raw, valid = raw.reshape(BV // V, V * N, -1), valid.reshape(BV // V, V * N)
            positions = None if positions is None else positions.reshape(BV // V, V * N, 3)
        if self.cfg.pooling == "attention":
            pooled, attn = self.pool(raw, valid)
        else:
            pooled, attn = average_pooling(raw, valid, self.cfg.num_queries), None
        return GSTOutput(raw, valid, pooled, attn, field, positions)

    def depth_bins(self, depth: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Dense-depth ablation: the patch's depth as DENSE_DEPTH_BINS^2 masked-mean log-depth scalars,
        (B, N_p, bins^2). Bins are adaptive-pooling cells: with a patch size not divisible by the bin count
        (14 px into 4 bins) neighbouring cells share a pixel row, but no cell crosses a patch border."""
        b = DENSE_DEPTH_BINS
        gh, gw = self.grid
        w = valid.to(depth.dtype)[:, None]
        log_d = torch.where(valid[:, None], depth.clamp_min(1e-3).log(), torch.zeros_like(depth))
        out = (gh * b, gw * b)
        binned = F.adaptive_avg_pool2d(log_d * w, out) / F.adaptive_avg_pool2d(w, out).clamp_min(1e-6)
        binned = binned.view(depth.shape[0], gh, b, gw, b).permute(0, 1, 3, 2, 4)
        return binned.reshape(depth.shape[0], gh * gw, b * b)
