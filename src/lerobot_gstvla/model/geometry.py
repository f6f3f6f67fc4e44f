"""Camera geometry (docs/method.md §0 and §2, step 1).

Conventions, used everywhere in this project:
- Camera frame with OpenCV axes: x right, y down, z forward, metres.
- Pixel coordinates are continuous with the image spanning [0, W] x [0, H]; the centre of pixel
  (row i, column j) is at (u, v) = (j + 0.5, i + 0.5). A centred camera has c = (W / 2, H / 2), as
  MuJoCo's and robosuite's intrinsics do. With this convention a resize by (sx, sy) maps u -> sx u
  exactly, so K is rescaled by diag(sx, sy, 1) with no half-pixel terms.
- ``K`` is always the intrinsics of the image the model actually sees.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def intrinsics_from_fovy(fovy_deg: float, height: int, width: int) -> torch.Tensor:
    """Pinhole K of a camera with a vertical field of view and square pixels (MuJoCo's model)."""
    f = 0.5 * height / torch.tan(torch.deg2rad(torch.tensor(fovy_deg, dtype=torch.float64)) / 2)
    return torch.tensor(
        [[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]], dtype=torch.float64
    ).float()


def resize_intrinsics(K: torch.Tensor, old_hw: tuple[int, int], new_hw: tuple[int, int]) -> torch.Tensor:
    """K (..., 3, 3) for an image resized from ``old_hw`` to ``new_hw`` (H, W)."""
    sy, sx = new_hw[0] / old_hw[0], new_hw[1] / old_hw[1]
    scale = torch.tensor([sx, sy, 1.0], dtype=K.dtype, device=K.device)
    return K * scale[:, None]  # rows 0 and 1 scaled: fx, cx by sx; fy, cy by sy


def shift_views(
    images: torch.Tensor, depth: torch.Tensor | None, K: torch.Tensor, shifts: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """Translate each view in its image plane by whole pixels, with K's principal point moved along.

    images (B, C, H, W), depth (B, 1, H, W) or None, K (B, 3, 3), shifts (B, 2) long (dx, dy): the pixel
    at (u, v) moves to (u + dx, v + dy) and c becomes (cx + dx, cy + dy), so every pixel that stays in
    view back-projects to the same camera-frame point as before (the camera itself does not move).
    Pixels shifted in from outside repeat the border colour and have no depth (0, invalid).
    """
    _, _, H, W = images.shape
    s = int(shifts.abs().max()) if shifts.numel() else 0
    if s == 0:
        return images, depth, K
    rgb = F.pad(images, (s, s, s, s), mode="replicate")
    dep = None if depth is None else F.pad(depth, (s, s, s, s), value=0.0)
    out_rgb, out_dep = [], []
    for b, (dx, dy) in enumerate(shifts.tolist()):
        rows, cols = slice(s - dy, s - dy + H), slice(s - dx, s - dx + W)
        out_rgb.append(rgb[b, :, rows, cols])
        if dep is not None:
            out_dep.append(dep[b, :, rows, cols])
    K = K.clone()
    K[:, :2, 2] += shifts.to(K.dtype)
    return torch.stack(out_rgb), None if dep is None else torch.stack(out_dep), K


def transform_points(points: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """Points (B, N, 3) through the rigid transforms T (B, 4, 4): R p + t per row of the batch."""
    return points @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]


def reference_from_cameras(world_from_camera: torch.Tensor) -> torch.Tensor:
    """Each camera's pose in the first camera's frame: world_from_camera (B, V, 4, 4) ->
    reference_from_camera (B, V, 4, 4) = inv(world_from_camera[:, 0]) @ world_from_camera[:, v] (the
    first is the identity). The inverse of a rigid transform is taken in closed form, [R^T, -R^T t]."""
    T0 = world_from_camera[:, 0]
    inv = torch.zeros_like(T0)
    inv[:, :3, :3] = T0[:, :3, :3].transpose(1, 2)
    inv[:, :3, 3] = -(inv[:, :3, :3] @ T0[:, :3, 3:4])[..., 0]
    inv[:, 3, 3] = 1.0
    return inv[:, None] @ world_from_camera


def pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Homogeneous pixel centres (H, W, 3): [j + 0.5, i + 0.5, 1]."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype) + 0.5,
        torch.arange(width, device=device, dtype=dtype) + 0.5,
        indexing="ij",
    )
    return torch.stack([u, v, torch.ones_like(u)], dim=-1)


def pixel_rays(K: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Camera-frame rays K^-1 [u, v, 1] through every pixel centre, with z = 1: (B, H, W, 3)."""
    pix = pixel_grid(height, width, device=K.device, dtype=K.dtype)  # (H, W, 3)
    return torch.einsum("bij,hwj->bhwi", torch.linalg.inv(K), pix)


def pixel_rays_at(K: torch.Tensor, index: torch.Tensor, width: int) -> torch.Tensor:
    """The rays of ``pixel_rays`` at flat row-major pixel indices ``index`` (B, R) of images ``width``
    pixels wide: (B, R, 3), z = 1, computed for those pixels only."""
    u = (index % width).to(K.dtype) + 0.5
    v = torch.div(index, width, rounding_mode="floor").to(K.dtype) + 0.5
    pix = torch.stack([u, v, torch.ones_like(u)], dim=-1)  # (B, R, 3) homogeneous pixel centres
    return pix @ torch.linalg.inv(K).transpose(1, 2)


def valid_depth_mask(depth: torch.Tensor) -> torch.Tensor:
    """True where depth is a usable metric measurement (finite and > 0)."""
    return torch.isfinite(depth) & (depth > 0)


def backproject(depth: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """p_uv = D[u, v] K^-1 [u, v, 1] for every pixel.

    depth: (B, 1, H, W) metres, 0 / negative / non-finite = invalid; K: (B, 3, 3).
    Returns points (B, H, W, 3) camera frame (zero at invalid pixels) and valid (B, H, W).
    """
    valid = valid_depth_mask(depth[:, 0])  # (B, H, W)
    d = torch.where(valid, depth[:, 0], torch.zeros_like(depth[:, 0]))
    rays = pixel_rays(K, depth.shape[-2], depth.shape[-1])  # (B, H, W, 3)
    return rays * d[..., None], valid


def patch_anchors(
    points: torch.Tensor, valid: torch.Tensor, patch_size: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-patch anchor p_k = mean of the patch's valid back-projected points.

    points: (B, H, W, 3); valid: (B, H, W); patch_size: pixels per patch side (from the encoder).
    Returns anchors (B, N_p, 3) row-major over the patch grid (zero for invalid patches),
    patch_valid (B, N_p) bool, and the valid-pixel count per patch (B, N_p).
    """
    B, H, W, _ = points.shape
    if H % patch_size or W % patch_size:
        raise ValueError(
            f"image {H}x{W} is not a whole number of {patch_size}-pixel patches; resize the image "
            f"(and K) to a multiple of the encoder's patch size"
        )
    w = valid.to(points.dtype)[:, None]  # (B, 1, H, W)
    summed = F.avg_pool2d(points.permute(0, 3, 1, 2) * w, patch_size) * patch_size**2  # (B, 3, gh, gw)
    count = F.avg_pool2d(w, patch_size) * patch_size**2  # (B, 1, gh, gw)
    anchors = summed / count.clamp_min(1.0)
    patch_valid = count[:, 0] > 0
    return anchors.flatten(2).transpose(1, 2), patch_valid.flatten(1), count.flatten(1)


def patch_normals(
    points: torch.Tensor, valid: torch.Tensor, patch_size: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-patch unit surface normal from the point map (for the surface-normal token ablation).

    The normal at a pixel is the cross product of the point map's horizontal and vertical
    differences, oriented towards the camera; a patch's normal is the normalised mean of its valid
    pixel normals. Returns normals (B, N_p, 3) and normal_valid (B, N_p).
    """
    du = points[:, :, 1:] - points[:, :, :-1]  # (B, H, W-1, 3)
    dv = points[:, 1:] - points[:, :-1]  # (B, H-1, W, 3)
    n = torch.cross(du[:, :-1], dv[:, :, :-1], dim=-1)  # (B, H-1, W-1, 3)
    ok = valid[:, 1:, 1:] & valid[:, :-1, 1:] & valid[:, 1:, :-1] & valid[:, :-1, :-1]
    n = F.normalize(n, dim=-1) * ok[..., None]
    n = torch.where((n * points[:, 1:, 1:]).sum(-1, keepdim=True) > 0, -n, n)  # face the camera
    n = F.pad(n.permute(0, 3, 1, 2), (0, 1, 0, 1))  # back to (B, 3, H, W)
    ok = F.pad(ok[:, None].to(n.dtype), (0, 1, 0, 1))
    mean = F.avg_pool2d(n, patch_size)
    count = F.avg_pool2d(ok, patch_size)[:, 0] * patch_size**2
    normals = F.normalize(mean.flatten(2).transpose(1, 2), dim=-1)
    return normals, count.flatten(1) > 0
