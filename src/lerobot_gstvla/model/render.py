"""Differentiable depth rendering from the Gaussian field, and the SILog depth loss (docs/method.md §3).

For a camera ray with origin o = 0 (the camera centre) and unit direction d:

    D_render(r) = sum_k w_k (c_k . d),     w_k = alpha_k^(r) prod_{j<k} (1 - alpha_j^(r)),
    alpha_k^(r) = alpha_k exp(-1/2 (t_k - c_k . d)^2 / (d^T Sigma_k d)),   t_k = ||c_k - o||,

with the Gaussians ordered front to back. Options (``RenderConfig``), the paper's reading first:
- ``order``: "z" sorts once per image by camera-frame depth z (as 3D Gaussian Splatting does); "ray"
  sorts per ray by c_k . d, the distance along that ray (the two differ for off-axis rays);
- ``distance``: "paper" uses (t_k - c_k . d); "perpendicular" uses the exact ray-to-centre distance
  ||c_k - (c_k . d) d||. (The paper's term is a proxy: for a centre at perpendicular distance rho
  it is about rho^2 / (2 t), so the paper's falloff is much wider than the Gaussian.)
- ``alpha_max`` clamps per-ray opacity below 1; ``normalize_weights`` divides by sum_k w_k;
- ``compare_z_depth`` multiplies the rendered ray distance by d_z so it is a z-depth like the target;
- ``num_rays`` renders a random subset of valid target pixels, ``target_downsample`` a coarser target.

Memory: rays are processed in chunks of ``ray_chunk``; the backward pass recomputes one chunk at a
time, so forward and backward hold one chunk's (B, chunk, N) intermediates at once. ``render_rays_reference`` is the
plain all-rays-at-once implementation the chunked path is tested against.

    L_depth = (1/n) sum d_i^2 - (lambda / n^2) (sum d_i)^2,   d_i = log D_render,i - log D_target,i
over valid target pixels of each image, averaged over the images that have any.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F

from lerobot_gstvla.model.config import RenderConfig
from lerobot_gstvla.model.geometry import pixel_rays_at, valid_depth_mask
from lerobot_gstvla.model.gst import GaussianField


def sort_front_to_back(field: GaussianField) -> GaussianField:
    """Reorder each image's Gaussians by camera-frame z (invalid ones last)."""
    z = field.means[..., 2].masked_fill(~field.valid, float("inf"))
    order = z.argsort(dim=-1)  # (B, N)

    def take(x):
        return torch.gather(x, 1, order.view(*order.shape, *([1] * (x.dim() - 2))).expand_as(x))

    return GaussianField(take(field.means), take(field.log_scales), take(field.opacities), take(field.valid))


def composite(
    field: GaussianField, dirs: torch.Tensor, cfg: RenderConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """Front-to-back compositing of a sorted field along unit rays.

    dirs: (B, R, 3) unit directions. Returns the ray distance sum_k w_k (c_k . d) and the accumulated
    weight sum_k w_k, both (B, R).
    """
    means, var_axes = field.means, torch.exp(2 * field.log_scales)  # (B, N, 3)
    proj = torch.einsum("brc,bnc->brn", dirs, means)  # c_k . d, (B, R, N)
    if cfg.distance == "paper":
        offset2 = (means.norm(dim=-1)[:, None, :] - proj) ** 2  # (t_k - c_k . d)^2
    elif cfg.distance == "perpendicular":
        offset2 = ((means**2).sum(-1)[:, None, :] - proj**2).clamp_min(0.0)  # ||c - (c.d) d||^2
    else:
        raise ValueError(f"render.distance={cfg.distance!r}; expected 'paper' or 'perpendicular'")
    ray_var = torch.einsum("brc,bnc->brn", dirs**2, var_axes)  # d^T Sigma_k d
    in_front = field.valid[:, None, :] & (proj > 0)
    alpha = field.opacities[:, None, :] * torch.exp(-0.5 * offset2 / ray_var)
    alpha = torch.where(in_front, alpha.clamp(max=cfg.alpha_max), torch.zeros_like(alpha))
    if cfg.order == "ray":  # front to back along each ray; Gaussians behind the camera last
        order = proj.masked_fill(~in_front, float("inf")).argsort(dim=-1)
        alpha, proj = alpha.gather(-1, order), proj.gather(-1, order)
    transmittance = torch.cumprod(1 - alpha, dim=-1)
    transmittance = torch.cat([torch.ones_like(transmittance[..., :1]), transmittance[..., :-1]], dim=-1)
    weights = alpha * transmittance  # w_k, (B, R, N)
    return (weights * proj).sum(-1), weights.sum(-1)


def finish_depth(
    distance: torch.Tensor, acc: torch.Tensor, dirs: torch.Tensor, cfg: RenderConfig
) -> torch.Tensor:
    if cfg.normalize_weights:
        distance = distance / acc.clamp_min(1e-6)
    return distance * dirs[..., 2] if cfg.compare_z_depth else distance


def render_rays_reference(
    field: GaussianField, dirs: torch.Tensor, cfg: RenderConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """All rays at once (reference for tests). dirs (B, R, 3) unit. Returns depth (B, R) and acc (B, R)."""
    distance, acc = composite(sort_front_to_back(field), dirs, cfg)
    return finish_depth(distance, acc, dirs, cfg), acc


class _ChunkedComposite(torch.autograd.Function):
    """``composite`` over ray chunks; backward recomputes one chunk at a time (bounded memory)."""

    @staticmethod
    def forward(ctx, means, log_scales, opacities, valid, dirs, cfg):
        field = GaussianField(means, log_scales, opacities, valid)
        with torch.no_grad():
            outs = [
                composite(field, dirs[:, i : i + cfg.ray_chunk], cfg)
                for i in range(0, dirs.shape[1], cfg.ray_chunk)
            ]
        ctx.save_for_backward(means, log_scales, opacities, valid, dirs)
        ctx.cfg = cfg
        return tuple(torch.cat(x, dim=1) for x in zip(*outs, strict=True))

    @staticmethod
    def backward(ctx, grad_distance, grad_acc):
        means, log_scales, opacities, valid, dirs = ctx.saved_tensors
        cfg = ctx.cfg
        leaves = [t.detach().requires_grad_(True) for t in (means, log_scales, opacities)]
        grads = [torch.zeros_like(t) for t in leaves]
        for i in range(0, dirs.shape[1], cfg.ray_chunk):
            sl = slice(i, i + cfg.ray_chunk)
            with torch.enable_grad():
                outs = composite(GaussianField(*leaves, valid), dirs[:, sl], cfg)
                chunk_grads = torch.autograd.grad(outs, leaves, (grad_distance[:, sl], grad_acc[:, sl]))
            for g, cg in zip(grads, chunk_grads, strict=True):
                g += cg
        return *grads, None, None, None


# ---- fused path (render.fused): the chunk's compositing and its hand-derived backward as two pure
# functions that torch.compile turns into a few fused loops each. Layout: means_t, var_t (B, 3, N) so that
# the Gaussian axis is contiguous, norm = ||c_k|| (B, N), dirs (B, R, 3); every (B, R, N) quantity is
# recomputed in backward instead of stored, as in the plain chunked path.
#
# Backward of D = sum_k w_k p_k and A = sum_k w_k with w_k = a_k T_k, T_k = prod_{j<k} (1 - a_j):
#   dL/dw_k = c_k = g_D p_k + g_A,    dL/dp_k |direct = g_D w_k,
#   dL/da_k = T_k c_k - (sum_{m>k} w_m c_m) / (1 - a_k)    (a_k <= alpha_max < 1),
# and sum_{m>k} w_m c_m = (g_D D + g_A A) - cumsum_k(w c). Then a = o exp(u), u = -off^2 / (2 v) with
# v = d^T Sigma d, off = ||c|| - p (paper) or off^2 = ||c||^2 - p^2 (perpendicular), p = c . d.


def _dot(dirs: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
    """(B, R, 3) x (B, 3, N) -> (B, R, N) as three broadcast products (fuses; a K=3 matmul does not)."""
    return sum(dirs[:, :, i : i + 1] * cols[:, None, i] for i in range(3))


def _exclusive(t_incl: torch.Tensor) -> torch.Tensor:
    return F.pad(t_incl[..., :-1], (1, 0), value=1.0)  # T_k = prod_{j<k} from prod_{j<=k}


def _fused_forward(means_t, var_t, norm, opac, valid, dirs, alpha_max: float, paper: bool):
    proj = _dot(dirs, means_t)  # (B, R, N)
    off2 = (norm[:, None] - proj) ** 2 if paper else (norm * norm)[:, None] - proj * proj
    a_raw = opac[:, None] * torch.exp(-0.5 * off2 / _dot(dirs * dirs, var_t))
    a = torch.where(valid[:, None] & (proj > 0), a_raw.clamp(max=alpha_max), 0.0)
    w = a * _exclusive(torch.cumprod(1 - a, -1))
    return (w * proj).sum(-1), w.sum(-1)  # (B, R) twice


def _fused_backward(means_t, var_t, norm, opac, valid, dirs, D, A, gD, gA, alpha_max: float, paper: bool):
    proj = _dot(dirs, means_t)
    off = norm[:, None] - proj
    off2 = off * off if paper else (norm * norm)[:, None] - proj * proj
    inv_v = 1.0 / _dot(dirs * dirs, var_t)
    e = torch.exp(-0.5 * off2 * inv_v)
    a_raw = opac[:, None] * e
    front = valid[:, None] & (proj > 0)
    a = torch.where(front, a_raw.clamp(max=alpha_max), 0.0)
    one_minus = 1 - a
    T = _exclusive(torch.cumprod(one_minus, -1))
    w = a * T
    c = gD[..., None] * proj + gA[..., None]  # dL/dw
    after = (gD * D + gA * A)[..., None] - torch.cumsum(w * c, -1)  # sum_{m>k} w_m c_m
    g_a_raw = torch.where(front & (a_raw <= alpha_max), T * c - after / one_minus, 0.0)  # clamp passes <=
    g_off2 = -0.5 * g_a_raw * a_raw * inv_v
    g_v = -g_off2 * off2 * inv_v
    g_proj = gD[..., None] * w
    if paper:
        g_off = 2 * off * g_off2
        g_proj, g_norm = g_proj - g_off, g_off.sum(1)
    else:
        g_off2 = torch.where(off2 > 0, g_off2, 0.0)  # the reference clamps off^2 at 0
        g_proj, g_norm = g_proj - 2 * proj * g_off2, 2 * norm * g_off2.sum(1)
    g_means_t = torch.stack([(g_proj * dirs[:, :, i : i + 1]).sum(1) for i in range(3)], 1)  # (B, 3, N)
    g_var_t = torch.stack([(g_v * dirs[:, :, i : i + 1] ** 2).sum(1) for i in range(3)], 1)
    return g_means_t, g_var_t, g_norm, (g_a_raw * e).sum(1)


@functools.cache
def _compiled(fn):
    return torch.compile(fn, dynamic=False, fullgraph=True)


def _ray_chunks(dirs: torch.Tensor, *per_ray: torch.Tensor, size: int):
    """Chunks of ``size`` rays (the last one padded with the optical axis and zero gradients), so that
    one compiled shape serves every chunk."""
    n = dirs.shape[1]
    pad = -n % size
    if pad:
        axis = torch.zeros_like(dirs[:, :pad])
        axis[..., 2] = 1.0
        dirs = torch.cat([dirs, axis], dim=1)
        per_ray = [F.pad(t, (0, pad)) for t in per_ray]
    for i in range(0, n + pad, size):
        yield dirs[:, i : i + size], *(t[:, i : i + size] for t in per_ray)


def _columns(means: torch.Tensor, var: torch.Tensor):
    """The fused functions' inputs: means and axis variances as (B, 3, N), and ||c_k|| (B, N)."""
    return means.transpose(1, 2).contiguous(), var.transpose(1, 2).contiguous(), means.norm(dim=-1)


def _fused_chunk(cfg: RenderConfig, dirs: torch.Tensor) -> int:
    """Rays per fused chunk: ``ray_chunk`` rays over the whole batch, so that a chunk's (B, rays, N)
    intermediates stay cache-sized whatever the batch."""
    return max(1, min(cfg.ray_chunk // dirs.shape[0], dirs.shape[1]))


class _FusedComposite(torch.autograd.Function):
    """``composite`` (order "z") with the hand-derived backward above, both compiled; chunked like
    ``_ChunkedComposite`` so memory stays at one chunk of (B, chunk, N)."""

    @staticmethod
    def forward(ctx, means, log_scales, opacities, valid, dirs, cfg, compiled):
        size = _fused_chunk(cfg, dirs)
        means_t, var_t, norm = _columns(means, torch.exp(2 * log_scales))
        fwd = _compiled(_fused_forward) if compiled else _fused_forward
        paper = cfg.distance == "paper"
        outs = [
            fwd(means_t, var_t, norm, opacities, valid, d, cfg.alpha_max, paper)
            for (d,) in _ray_chunks(dirs, size=size)
        ]
        n = dirs.shape[1]
        distance, acc = (torch.cat(x, dim=1)[:, :n] for x in zip(*outs, strict=True))
        ctx.save_for_backward(means, log_scales, opacities, valid, dirs, distance, acc)
        ctx.cfg, ctx.compiled = cfg, compiled
        return distance, acc

    @staticmethod
    def backward(ctx, grad_distance, grad_acc):
        means, log_scales, opacities, valid, dirs, distance, acc = ctx.saved_tensors
        cfg = ctx.cfg
        size = _fused_chunk(cfg, dirs)
        var = torch.exp(2 * log_scales)
        means_t, var_t, norm = _columns(means, var)
        bwd = _compiled(_fused_backward) if ctx.compiled else _fused_backward
        paper = cfg.distance == "paper"
        sums = None
        chunks = _ray_chunks(
            dirs, distance, acc, grad_distance.contiguous(), grad_acc.contiguous(), size=size
        )
        for d, D, A, gD, gA in chunks:
            part = bwd(means_t, var_t, norm, opacities, valid, d, D, A, gD, gA, cfg.alpha_max, paper)
            sums = list(part) if sums is None else [s + p for s, p in zip(sums, part, strict=True)]
        g_means_t, g_var_t, g_norm, g_opac = sums
        g_means = g_means_t.transpose(1, 2) + (g_norm / norm.clamp_min(1e-12))[..., None] * means
        return g_means, g_var_t.transpose(1, 2) * 2 * var, g_opac, None, None, None, None


def render_rays(
    field: GaussianField, dirs: torch.Tensor, cfg: RenderConfig, compiled: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """Chunked rendering with bounded memory; same result as ``render_rays_reference``. Compositing runs
    in at least float32 whatever the model's dtype (transmittance products lose too much in bf16).
    ``cfg.fused`` picks the hand-derived backward, compiled unless ``compiled=False`` (tests)."""
    f = sort_front_to_back(field)

    def wide(t):
        return t.to(torch.promote_types(t.dtype, torch.float32))  # bf16 -> float32; float64 stays

    params = (wide(f.means), wide(f.log_scales), wide(f.opacities))
    if cfg.fused:
        distance, acc = _FusedComposite.apply(*params, f.valid, wide(dirs.detach()), cfg, compiled)
    else:
        distance, acc = _ChunkedComposite.apply(*params, f.valid, wide(dirs.detach()), cfg)
    return finish_depth(distance, acc, dirs, cfg), acc


def silog_loss(
    pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, lam: float, min_depth: float
) -> torch.Tensor:
    """Scale-invariant log loss per image, averaged over images with at least one valid pixel.

    pred, target, valid: (B, R). (1 - lam) (log s)^2 for a prediction uniformly scaled by s.
    """
    w = valid.to(pred.dtype)
    # where, not a product with the mask: a masked-out NaN or inf target would still give NaN (0 * NaN)
    d = torch.where(valid, pred.clamp_min(min_depth).log() - target.clamp_min(min_depth).log(), 0.0)
    n = w.sum(-1)
    has = n > 0
    n = n.clamp_min(1.0)
    per_image = (d**2).sum(-1) / n - lam * (d.sum(-1) / n) ** 2
    return (per_image * has).sum() / has.sum().clamp_min(1)


def downsample_depth(depth: torch.Tensor, K: torch.Tensor, factor: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Masked mean-pool of a depth map by ``factor`` (invalid pixels ignored) with the matching K."""
    if factor == 1:
        return depth, K
    valid = valid_depth_mask(depth).to(depth.dtype)
    d = torch.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0) * valid
    pooled = F.avg_pool2d(d, factor) / F.avg_pool2d(valid, factor).clamp_min(1e-6)
    scale = torch.tensor([1.0 / factor, 1.0 / factor, 1.0], dtype=K.dtype, device=K.device)
    return pooled, K * scale[:, None]


def sample_rays(valid: torch.Tensor, num_rays: int | None, generator=None) -> torch.Tensor | None:
    """(B, R) flat indices of the target pixels L_depth renders: a uniform sample of ``num_rays`` valid
    pixels of each image (valid (B, P) bool), the ``num_rays`` smallest random keys with invalid pixels
    pushed to the end (topk instead of a full argsort: 2 ms instead of 13 ms for 16 images of 128 x 128);
    None (every pixel) when ``num_rays`` is None or covers the image."""
    if num_rays is None or num_rays >= valid.shape[1]:
        return None
    keys = torch.rand(valid.shape, generator=generator, device=valid.device) + (~valid).float() * 2
    return keys.topk(num_rays, dim=-1, largest=False).indices


def draw_rays(depth: torch.Tensor, K: torch.Tensor, cfg: RenderConfig, generator=None) -> torch.Tensor | None:
    """The rays ``depth_render_loss(field, depth, K, cfg)`` draws for the target depth (B, 1, H, W), drawn
    ahead (its ``rays``), so that the loss itself is a pure function."""
    target, _ = downsample_depth(depth, K, cfg.target_downsample)
    return sample_rays(valid_depth_mask(target.flatten(1)), cfg.num_rays, generator)


def depth_render_loss(
    field: GaussianField,
    depth: torch.Tensor,
    K: torch.Tensor,
    cfg: RenderConfig,
    generator: torch.Generator | None = None,
    rays: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_depth between the field's rendered depth and the target depth (B, 1, H, W) seen with K, on the
    target pixels ``rays`` (B, R) (flat indices, :func:`draw_rays`), drawn here when None.

    Returns the loss and {"rendered": (B, R), "target": (B, R), "valid": (B, R)} for inspection.
    """
    depth, K = downsample_depth(depth, K, cfg.target_downsample)
    B, _, H, W = depth.shape
    target = depth.reshape(B, H * W)
    valid = valid_depth_mask(target)
    if rays is None:
        rays = sample_rays(valid, cfg.num_rays, generator)
    if rays is None:  # every pixel
        rays = torch.arange(H * W, device=depth.device).expand(B, -1)
    else:
        target, valid = torch.gather(target, 1, rays), torch.gather(valid, 1, rays)
    # Rays of the sampled pixels only, normalised there: normalising the rays of every pixel (16 x 16384)
    # on the strided output of an einsum took 40 ms of a 370 ms training step (speed.md §4).
    dirs = F.normalize(pixel_rays_at(K, rays, W), dim=-1)  # (B, R, 3)
    target = torch.where(valid, target, torch.ones_like(target))
    # inside a compiled caller (loss.compile) the fused functions are traced into its graph, not compiled apart
    rendered, _ = render_rays(field, dirs, cfg, compiled=not torch.compiler.is_compiling())
    loss = silog_loss(rendered, target, valid, cfg.silog_lambda, cfg.min_depth)
    return loss, {"rendered": rendered, "target": target, "valid": valid}
