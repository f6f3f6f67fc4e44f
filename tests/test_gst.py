"""Gaussian Spatial Tokenizer (docs/method.md §2): formulas, masking and every ablation switch."""

import math
from dataclasses import replace

import pytest
import torch

from lerobot_gstvla.model.config import GSTConfig
from lerobot_gstvla.model.gst import GaussianSpatialTokenizer, fourier_encode, multiscale_pyramid

C, GRID, PATCH = 16, (4, 4), 8  # 32 x 32 px image, 16 patches
SMALL = GSTConfig(mlp_hidden=(24, 20), opacity_hidden=12, token_dim=32, num_queries=8, pool_heads=2)


def inputs(B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    feats = torch.randn(B, GRID[0] * GRID[1], C, generator=g)
    depth = 1.0 + torch.rand(B, 1, 32, 32, generator=g)
    K = torch.tensor([[40.0, 0, 16], [0, 40.0, 16], [0, 0, 1]]).expand(B, 3, 3)
    return feats, depth, K


def make(cfg=SMALL, seed=0):
    torch.manual_seed(seed)
    return GaussianSpatialTokenizer(cfg, feature_dim=C, grid=GRID, patch_size=PATCH)


def test_fourier_code_has_36_dims_and_matches_the_formula():
    c = torch.tensor([[0.15, -0.08, 0.42]])
    code = fourier_encode(c, octaves=6)
    assert code.shape == (1, 36)
    for octave in range(6):
        for i in range(3):
            angle = 2**octave * math.pi * c[0, i].item()
            assert math.isclose(code[0, 3 * octave + i].item(), math.sin(angle), abs_tol=1e-5)
            assert math.isclose(code[0, 18 + 3 * octave + i].item(), math.cos(angle), abs_tol=1e-5)


def test_pyramid_concatenates_block_means():
    f = torch.arange(16.0).view(1, 16, 1)  # 4x4 grid, value = row * 4 + col
    mip = multiscale_pyramid(f, (4, 4), (1, 2, 4))
    assert mip.shape == (1, 16, 3)
    # patch (0, 0): itself 0, its 2x2 block {0, 1, 4, 5} -> 2.5, the whole 4x4 grid -> 7.5
    assert mip[0, 0].tolist() == [0.0, 2.5, 7.5]
    # patch (3, 2) = 14: block {10, 11, 14, 15} -> 12.5
    assert mip[0, 14].tolist() == [14.0, 12.5, 7.5]


def test_output_shapes_and_residual_centroids():
    gst = make()
    feats, depth, K = inputs()
    out = gst(feats, depth, K)
    assert out.raw_tokens.shape == (2, 16, 32) and out.pooled.shape == (2, 8, 32)
    assert out.pool_attention.shape == (2, 8, 16)
    assert torch.allclose(out.pool_attention.sum(-1), torch.ones(2, 8), atol=1e-5)
    f = out.field
    assert f.means.shape == (2, 16, 3) and f.log_scales.shape == (2, 16, 3) and f.opacities.shape == (2, 16)
    # c_k = p_k + mu_k with mu the first three outputs of f_theta
    from lerobot_gstvla.model.geometry import backproject, patch_anchors

    anchors, _, _ = patch_anchors(*backproject(depth, K), PATCH)
    raw = gst.param_head(feats)[..., :3]
    mu = 0.1 * torch.tanh(raw / 0.1)  # the soft offset bound, max_offset = 0.1 m
    assert torch.allclose(f.means, anchors + mu, atol=1e-6)
    assert ((f.opacities > 0) & (f.opacities < 1)).all()


@pytest.mark.parametrize("n", [64, 128, 256])
def test_number_of_pooled_tokens_follows_the_config(n):
    gst = make(replace(SMALL, num_queries=n))
    assert gst(*inputs(B=1)).pooled.shape == (1, n, 32)


def test_offsets_are_softly_bounded_by_max_offset():
    gst = make(replace(SMALL, max_offset=0.05))
    feats, depth, K = inputs()
    with torch.no_grad():
        gst.param_head[-1].bias[:3] = torch.tensor([100.0, -100.0, 0.0])  # a huge raw offset
    from lerobot_gstvla.model.geometry import backproject, patch_anchors

    anchors, _, _ = patch_anchors(*backproject(depth, K), PATCH)
    offset = gst(feats, depth, K).field.means - anchors
    assert offset.abs().max() <= 0.05 + 1e-6 and torch.allclose(
        offset[..., 0], torch.full_like(offset[..., 0], 0.05), atol=1e-3
    )
    unbounded = make(replace(SMALL, max_offset=None))
    with torch.no_grad():
        unbounded.param_head[-1].bias[:3] = torch.tensor([100.0, -100.0, 0.0])
    assert (unbounded(feats, depth, K).field.means - anchors).abs().max() > 50


def test_mu_zero_pins_centroids_to_the_depth_anchors():
    gst = make(replace(SMALL, learn_offset=False))
    feats, depth, K = inputs()
    from lerobot_gstvla.model.geometry import backproject, patch_anchors

    anchors, _, _ = patch_anchors(*backproject(depth, K), PATCH)
    assert torch.allclose(gst(feats, depth, K).field.means, anchors)


def test_isotropic_covariance_has_equal_axes():
    s = make(replace(SMALL, isotropic=True))(*inputs()).field.log_scales
    assert torch.allclose(s[..., 0], s[..., 1]) and torch.allclose(s[..., 1], s[..., 2])
    s_aniso = make()(*inputs()).field.log_scales
    assert not torch.allclose(s_aniso[..., 0], s_aniso[..., 1])


def test_alpha_one_ablation_sets_every_valid_opacity_to_one():
    gst = make(replace(SMALL, learn_opacity=False))
    assert torch.equal(gst(*inputs()).field.opacities, torch.ones(2, 16))
    assert not hasattr(gst, "opacity_head")


def test_learned_2d_position_makes_tokens_blind_to_depth():
    feats, depth, K = inputs()
    for pe, should_change in [("learned2d", False), ("fourier3d", True)]:
        gst = make(replace(SMALL, position_encoding=pe, learn_offset=False))
        a = gst(feats, depth, K).raw_tokens
        b = gst(feats, depth * 1.5, K).raw_tokens
        assert (not torch.allclose(a, b)) == should_change, pe


def test_average_pooling_is_the_mean_of_contiguous_token_groups():
    gst = make(replace(SMALL, pooling="average", num_queries=4))
    out = gst(*inputs())
    assert out.pool_attention is None
    assert torch.allclose(out.pooled[:, 0], out.raw_tokens[:, :4].mean(1), atol=1e-6)
    assert torch.allclose(out.pooled[:, 3], out.raw_tokens[:, 12:].mean(1), atol=1e-6)


@pytest.mark.parametrize(
    "token_type,extra", [("point", 36), ("surface_normal", 39), ("dense_depth", 16), ("rgb", 36)]
)
def test_alternative_token_types(token_type, extra):
    gst = make(replace(SMALL, token_type=token_type))
    assert gst.token_proj.in_features == C + extra
    out = gst(*inputs())
    assert out.field is None and out.pooled.shape == (2, 8, 32)
    assert torch.isfinite(out.pooled).all()


def test_rgb_tokens_read_no_depth():
    gst = make(replace(SMALL, token_type="rgb"))
    feats, depth, K = inputs()
    out = gst(feats, depth, K)
    depth[:, :, :16] = 0.0  # half the image without depth, the rest moved 3 m away
    depth[:, :, 16:] += 3.0
    again = gst(feats, depth, K)
    assert out.raw_mask.all() and again.raw_mask.all()
    assert torch.equal(out.raw_tokens, again.raw_tokens) and torch.equal(out.pooled, again.pooled)
    # each token is W_tok [F_k; learned 2D position_k]
    expected = gst.token_proj(torch.cat([feats, gst.pos_embed.expand(2, -1, -1)], -1))
    assert torch.allclose(out.raw_tokens, expected, atol=1e-6)


def test_dense_depth_tokens_see_the_patch_depth():
    gst = make(replace(SMALL, token_type="dense_depth"))
    feats, depth, K = inputs()
    bins = gst.depth_bins(depth, torch.ones_like(depth[:, 0], dtype=torch.bool))
    # bin (0, 0) of patch 0 is the mean log depth of pixels [0:2, 0:2]
    assert math.isclose(bins[0, 0, 0].item(), depth[0, 0, :2, :2].log().mean().item(), rel_tol=1e-5)


def test_invalid_depth_gives_finite_tokens_and_masks_empty_patches():
    gst = make()
    feats, depth, K = inputs()
    depth[0, 0, :8, :8] = float("nan")  # patch 0 of image 0
    depth[0, 0, :8, 8:16] = 0.0  # patch 1
    depth[0, 0, 8:16, :8] = -1.0  # patch 4
    depth[0, 0, 8:16, 8:16] = float("inf")  # patch 5
    out = gst(feats, depth, K)
    assert out.raw_mask[0, [0, 1, 4, 5]].tolist() == [False] * 4 and out.raw_mask[0].sum() == 12
    assert out.raw_mask[1].all()
    for t in (out.raw_tokens, out.pooled, out.field.means, out.field.opacities, out.pool_attention):
        assert torch.isfinite(t).all()
    assert torch.equal(out.raw_tokens[0, 0], torch.zeros(32))
    assert out.pool_attention[0, :, [0, 1, 4, 5]].abs().max() == 0  # masked out of pooling
    assert out.field.opacities[0, [0, 1, 4, 5]].abs().max() == 0  # and out of rendering


def test_an_image_without_any_valid_depth_stays_finite():
    gst = make()
    feats, depth, K = inputs()
    depth[1] = 0.0
    out = gst(feats, depth, K)
    assert not out.raw_mask[1].any()
    assert torch.isfinite(out.pooled).all() and torch.equal(out.pooled[1], torch.zeros(8, 32))


def test_dense_depth_tokens_at_the_papers_patch_size_14():
    torch.manual_seed(0)
    gst = GaussianSpatialTokenizer(
        replace(SMALL, token_type="dense_depth"), feature_dim=C, grid=(2, 3), patch_size=14
    )
    depth = 0.5 + torch.rand(1, 1, 28, 42)
    bins = gst.depth_bins(depth, torch.ones_like(depth[:, 0], dtype=torch.bool))
    assert bins.shape == (1, 6, 16)
    log_d = depth[0, 0].log()
    # 14 px into 4 adaptive cells: rows/cols [0, 4), [3, 7), [7, 11), [10, 14) of each patch
    assert math.isclose(bins[0, 0, 0].item(), log_d[0:4, 0:4].mean().item(), rel_tol=1e-5)
    assert math.isclose(bins[0, 0, 5].item(), log_d[3:7, 3:7].mean().item(), rel_tol=1e-5)
    # patch 4 = row 1, column 1 (pixels 14-27 x 14-27); its last cell is [24, 28) x [24, 28)
    assert math.isclose(bins[0, 4, 15].item(), log_d[24:28, 24:28].mean().item(), rel_tol=1e-5)
    feats = torch.randn(1, 6, C)
    K = torch.tensor([[[30.0, 0, 21], [0, 30.0, 14], [0, 0, 1]]])
    out = gst(feats, depth, K)
    assert out.pooled.shape == (1, 8, 32) and torch.isfinite(out.pooled).all()
