"""Camera geometry against hand calculations."""

import math

import torch

from lerobot_gstvla.model.geometry import (
    backproject,
    intrinsics_from_fovy,
    patch_anchors,
    patch_normals,
    resize_intrinsics,
    shift_views,
)


def K_of(fx=100.0, fy=120.0, cx=32.0, cy=24.0):
    return torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def project(K, p):
    uvw = K @ p
    return uvw[:2] / uvw[2]


def test_intrinsics_from_fovy_matches_mujoco_external_camera():
    # notes: external_camera_0 (fovy 43.3) at 224 px has fx = fy = 282.16, c = 112.
    K = intrinsics_from_fovy(43.3, 224, 224)
    assert abs(K[0, 0].item() - 282.16) < 0.01 and abs(K[1, 1].item() - 282.16) < 0.01
    assert K[0, 2].item() == 112.0 and K[1, 2].item() == 112.0


def test_resize_intrinsics_round_trips_pixel_coordinates():
    K = K_of()
    p = torch.tensor([0.3, -0.2, 1.7])
    uv = project(K, p)
    K2 = resize_intrinsics(K, (48, 64), (96, 224))  # sx = 3.5, sy = 2
    uv2 = project(K2, p)
    assert torch.allclose(uv2, uv * torch.tensor([3.5, 2.0]), atol=1e-5)
    back = resize_intrinsics(K2, (96, 224), (48, 64))
    assert torch.allclose(back, K, atol=1e-6)


def test_shift_views_keeps_every_pixel_on_its_3d_point():
    """A shift by (dx, dy) = (3, -2): pixel (row 10, col 20) moves to (row 8, col 23), K's c moves by
    (3, -2), and the moved pixel back-projects to the point the original did; the columns and the row
    shifted in have no depth and repeat the border colour."""
    K = K_of().expand(2, 3, 3)
    g = torch.Generator().manual_seed(0)
    images = torch.rand(2, 3, 48, 64, generator=g)
    depth = 0.5 + torch.rand(2, 1, 48, 64, generator=g)
    shifts = torch.tensor([[3, -2], [0, 0]])
    im2, d2, K2 = shift_views(images, depth, K, shifts)
    assert K2[0, 0, 2].item() == 35.0 and K2[0, 1, 2].item() == 22.0 and torch.equal(K2[1], K[1])
    assert torch.equal(im2[0, :, 8, 23], images[0, :, 10, 20]) and d2[0, 0, 8, 23] == depth[0, 0, 10, 20]
    before, _ = backproject(depth, K)
    after, valid = backproject(d2, K2)
    assert torch.allclose(after[0, 8, 23], before[0, 10, 20], atol=1e-6)
    # the 3 columns entering on the left and the 2 rows entering at the bottom: no depth, border colour
    assert not valid[0, :, :3].any() and not valid[0, -2:, :].any()
    assert valid[0].sum().item() == (64 - 3) * (48 - 2)
    assert torch.equal(im2[0, :, 5, 0], images[0, :, 7, 0])  # column 0 repeats the old column 0
    assert torch.equal(im2[1], images[1]) and torch.equal(d2[1], depth[1])  # a zero shift changes nothing
    # no shift at all returns the inputs; depth may be absent (the depth expert's case)
    same = shift_views(images, None, K, torch.zeros(2, 2, dtype=torch.long))
    assert same[0] is images and same[1] is None


def test_backprojected_fronto_parallel_plane_has_constant_z():
    K = K_of().expand(2, 3, 3)
    depth = torch.full((2, 1, 48, 64), 1.25)
    pts, valid = backproject(depth, K)
    assert valid.all()
    assert torch.allclose(pts[..., 2], torch.full((2, 48, 64), 1.25))
    # pixel (row 0, col 0) has centre (0.5, 0.5): x = (0.5 - 32) / 100 * 1.25
    assert math.isclose(pts[0, 0, 0, 0].item(), (0.5 - 32) / 100 * 1.25, rel_tol=1e-6)
    assert math.isclose(pts[0, 0, 0, 1].item(), (0.5 - 24) / 120 * 1.25, rel_tol=1e-6)
    # reprojection lands on the pixel centre
    uv = project(K[0], pts[0, 10, 20])
    assert torch.allclose(uv, torch.tensor([20.5, 10.5]), atol=1e-4)


def test_patch_anchors_average_only_valid_pixels_and_flag_empty_patches():
    K = K_of(cx=4.0, cy=4.0).expand(1, 3, 3)
    depth = torch.full((1, 1, 8, 8), 2.0)
    depth[0, 0, :4, :4] = float("nan")  # patch 0 fully invalid
    depth[0, 0, :4, 4:] = 0.0
    depth[0, 0, 0, 4] = 3.0  # patch 1: a single valid pixel
    depth[0, 0, 4:, :4] = torch.tensor([[1.0, 3.0, 1.0, 3.0]]).expand(4, 4)  # patch 2: mean z = 2
    pts, valid = backproject(depth, K)
    anchors, pvalid, count = patch_anchors(pts, valid, patch_size=4)
    assert pvalid.tolist() == [[False, True, True, True]]
    assert count.tolist() == [[0.0, 1.0, 16.0, 16.0]]
    assert torch.equal(anchors[0, 0], torch.zeros(3))
    assert torch.allclose(anchors[0, 1], pts[0, 0, 4])
    assert math.isclose(anchors[0, 2, 2].item(), 2.0, rel_tol=1e-6)
    assert torch.isfinite(anchors).all()


def test_patch_normals_of_a_fronto_parallel_plane_face_the_camera():
    K = K_of(fx=50, fy=50, cx=8.0, cy=8.0).expand(1, 3, 3)
    pts, valid = backproject(torch.full((1, 1, 16, 16), 1.0), K)
    normals, nvalid = patch_normals(pts, valid, patch_size=4)
    assert nvalid.all()
    assert torch.allclose(normals[0], torch.tensor([0.0, 0.0, -1.0]).expand(16, 3), atol=1e-5)
