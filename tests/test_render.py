"""Differentiable depth rendering and SILog (docs/method.md §3) against hand calculations."""

import math
from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

from lerobot_gstvla.model.config import GSTConfig, RenderConfig
from lerobot_gstvla.model.gst import GaussianField, GaussianSpatialTokenizer
from lerobot_gstvla.model.render import depth_render_loss, render_rays, render_rays_reference, silog_loss

CFG = RenderConfig()


def field(means, log_scales, opacities, dtype=torch.float32):
    m = torch.tensor(means, dtype=dtype)[None]
    s = torch.tensor(log_scales, dtype=dtype)[None]
    a = torch.tensor(opacities, dtype=dtype)[None]
    return GaussianField(m, s, a, torch.ones_like(a, dtype=torch.bool))


def axis_ray(dtype=torch.float32):
    return torch.tensor([[[0.0, 0.0, 1.0]]], dtype=dtype)


def test_one_gaussian_on_the_optical_axis_renders_its_own_depth():
    f = field([[0.0, 0.0, 2.0]], [[-3.0, -3.0, -3.0]], [0.7])
    depth, acc = render_rays(f, axis_ray(), CFG)
    # t_k - c.d = 0 so alpha^(r) = alpha: D = alpha * 2 raw, 2 when normalised
    assert math.isclose(depth.item(), 0.7 * 2.0, rel_tol=1e-6) and math.isclose(acc.item(), 0.7, rel_tol=1e-6)
    depth_n, _ = render_rays(f, axis_ray(), replace(CFG, normalize_weights=True))
    assert math.isclose(depth_n.item(), 2.0, rel_tol=1e-6)


def test_center_pixel_of_an_image_sees_the_axis_gaussian():
    f = field([[0.0, 0.0, 2.0]], [[-2.0, -2.0, -2.0]], [0.9])
    K = torch.tensor([[[10.0, 0, 2.5], [0, 10.0, 2.5], [0, 0, 1]]])  # 5x5 image, pixel (2, 2) centred
    target = torch.full((1, 1, 5, 5), 2.0)
    _, info = depth_render_loss(f, target, K, replace(CFG, normalize_weights=True, distance="perpendicular"))
    assert math.isclose(info["rendered"][0, 12].item(), 2.0, rel_tol=1e-6)


def test_two_gaussians_on_one_ray_composite_front_to_back():
    # given far-first: sorting must put z = 1 in front
    f = field([[0.0, 0.0, 3.0], [0.0, 0.0, 1.0]], [[-3.0] * 3, [-3.0] * 3], [0.5, 0.6])
    depth, acc = render_rays(f, axis_ray(), CFG)
    # w_near = 0.6, w_far = 0.5 (1 - 0.6) = 0.2 -> D = 0.6 * 1 + 0.2 * 3
    assert math.isclose(depth.item(), 1.2, rel_tol=1e-6) and math.isclose(acc.item(), 0.8, rel_tol=1e-6)


def test_per_ray_order_composites_along_the_ray_where_the_z_order_differs():
    # ray d = (1, 0, 1)/sqrt 2. A: z = 1.0 but 1.34 m along the ray; B: z = 1.2 but 0.64 m along it
    d = torch.tensor([[[1.0, 0.0, 1.0]]], dtype=torch.float64) / math.sqrt(2)
    A, B, sigma = [0.9, 0.0, 1.0], [-0.3, 0.0, 1.2], 0.8
    f = field([A, B], [[math.log(sigma)] * 3] * 2, [0.6, 0.7], dtype=torch.float64)
    cfg = replace(CFG, distance="perpendicular", compare_z_depth=False)

    def alpha_and_proj(c, opacity):  # the ray opacity by hand: rho^2 = |c|^2 - (c.d)^2
        proj = (c[0] + c[2]) / math.sqrt(2)
        return opacity * math.exp(-0.5 * (sum(x * x for x in c) - proj**2) / sigma**2), proj

    (aA, pA), (aB, pB) = alpha_and_proj(A, 0.6), alpha_and_proj(B, 0.7)
    by_ray = aB * pB + (1 - aB) * aA * pA  # B first along the ray
    by_z = aA * pA + (1 - aA) * aB * pB  # A first by camera z
    got_ray, acc = render_rays(f, d, replace(cfg, order="ray"))
    got_z, _ = render_rays(f, d, replace(cfg, order="z"))
    assert math.isclose(got_ray.item(), by_ray, rel_tol=1e-9) and math.isclose(
        got_z.item(), by_z, rel_tol=1e-9
    )
    assert math.isclose(acc.item(), aB + (1 - aB) * aA, rel_tol=1e-9) and abs(by_ray - by_z) > 0.05


def test_ray_opacity_follows_the_gaussian_falloff():
    sigma = 0.1
    c = torch.tensor([0.05, 0.0, 1.0], dtype=torch.float64)
    f = field([c.tolist()], [[math.log(sigma)] * 3], [0.8], dtype=torch.float64)
    d = axis_ray(torch.float64)
    for mode, offset in [("paper", c.norm().item() - 1.0), ("perpendicular", 0.05)]:
        _, acc = render_rays(f, d, replace(CFG, distance=mode))
        assert math.isclose(acc.item(), 0.8 * math.exp(-0.5 * offset**2 / sigma**2), rel_tol=1e-9), mode


def test_alpha_is_clamped_below_one():
    f = field([[0.0, 0.0, 2.0], [0.0, 0.0, 4.0]], [[-3.0] * 3] * 2, [1.0, 1.0])
    _, acc = render_rays(f, axis_ray(), CFG)
    assert math.isclose(acc.item(), 0.99 + 0.99 * 0.01, rel_tol=1e-6)


def test_off_axis_distance_is_converted_to_z_depth():
    c = torch.tensor([0.6, 0.0, 1.5])
    d = F.normalize(c, dim=0).view(1, 1, 3)
    f = field([c.tolist()], [[-3.0] * 3], [0.9])
    cfg = replace(CFG, normalize_weights=True)
    z, _ = render_rays(f, d, cfg)
    dist, _ = render_rays(f, d, replace(cfg, compare_z_depth=False))
    assert math.isclose(z.item(), 1.5, rel_tol=1e-6) and math.isclose(
        dist.item(), c.norm().item(), rel_tol=1e-6
    )


def test_gaussians_behind_the_camera_or_invalid_are_ignored():
    f = field([[0.0, 0.0, -2.0], [0.0, 0.0, 1.0]], [[-3.0] * 3] * 2, [0.9, 0.5])
    depth, _ = render_rays(f, axis_ray(), CFG)
    assert math.isclose(depth.item(), 0.5, rel_tol=1e-6)
    f2 = GaussianField(f.means, f.log_scales, f.opacities, torch.tensor([[True, False]]))
    assert render_rays(f2, axis_ray(), CFG)[1].item() == 0.0


def test_silog_is_zero_for_identical_maps_and_partly_scale_invariant():
    g = torch.Generator().manual_seed(0)
    t = 0.5 + torch.rand(3, 100, generator=g)
    v = torch.rand(3, 100, generator=g) > 0.2
    assert abs(silog_loss(t, t, v, 0.85, 1e-3).item()) < 1e-7
    s = 1.7
    expected = (1 - 0.85) * math.log(s) ** 2
    assert math.isclose(silog_loss(t * s, t, v, 0.85, 1e-3).item(), expected, rel_tol=1e-5)


def test_silog_ignores_invalid_pixels_and_images_without_valid_pixels():
    t = torch.ones(2, 4)
    pred = torch.tensor([[1.0, 1.0, 50.0, 1.0], [9.0, 9.0, 9.0, 9.0]])
    valid = torch.tensor([[True, True, False, True], [False] * 4])
    assert silog_loss(pred, t, valid, 0.85, 1e-3).item() == 0.0


def random_field(B=2, N=12, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(B, N, 3, generator=g, dtype=dtype) * 0.3 + torch.tensor([0, 0, 1.5], dtype=dtype)
    return GaussianField(
        means,
        torch.randn(B, N, 3, generator=g, dtype=dtype) * 0.3 - 2,
        torch.rand(B, N, generator=g, dtype=dtype),
        torch.ones(B, N, dtype=torch.bool),
    )


@pytest.mark.parametrize("distance,order", [("paper", "z"), ("perpendicular", "z"), ("perpendicular", "ray")])
def test_chunked_rendering_equals_the_reference_forward_and_backward(distance, order):
    cfg = replace(CFG, ray_chunk=7, distance=distance, order=order)
    f = random_field(dtype=torch.float64)
    leaves = [t.clone().requires_grad_(True) for t in f[:3]]
    dirs = F.normalize(
        torch.randn(2, 30, 3, dtype=torch.float64) * 0.2 + torch.tensor([0, 0, 1.0], dtype=torch.float64),
        dim=-1,
    )
    outs = []
    for fn in (render_rays, render_rays_reference):
        d, _ = fn(GaussianField(*leaves, f.valid), dirs, cfg)
        grads = torch.autograd.grad(d.square().sum(), leaves)
        outs.append((d, grads))
    assert torch.allclose(outs[0][0], outs[1][0], atol=1e-12)
    for a, b in zip(outs[0][1], outs[1][1], strict=True):
        assert torch.allclose(a, b, atol=1e-10)


def hard_field(seed=3, dtype=torch.float64):
    """Random field with what the fused path must get right: invalid Gaussians, one behind the camera,
    a near-opaque one that hits the alpha clamp and one exactly on the ray axis (perpendicular offset 0)."""
    f = random_field(B=2, N=9, dtype=dtype, seed=seed)
    means, log_scales, opacities = f.means.clone(), f.log_scales.clone(), f.opacities.clone()
    means[0, 2] = torch.tensor([0.1, 0.0, -0.5], dtype=dtype)  # behind the camera
    means[1, 4] = torch.tensor([0.0, 0.0, 1.2], dtype=dtype)  # on the optical axis
    opacities[1, 4], log_scales[1, 4] = 1.0, 0.5  # alpha above alpha_max: the clamp is active
    valid = torch.ones(2, 9, dtype=torch.bool)
    valid[0, 7:] = False
    return GaussianField(means, log_scales, opacities, valid)


def rays(n, seed=4, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(2, n, 3, generator=g, dtype=dtype) * 0.2 + torch.tensor([0, 0, 1.0], dtype=dtype)
    d[:, 0] = torch.tensor([0.0, 0.0, 1.0], dtype=dtype)
    return F.normalize(d, dim=-1)


def render_and_grads(fn, f, dirs, cfg, **kw):
    leaves = [t.clone().requires_grad_(True) for t in f[:3]]
    depth, acc = fn(GaussianField(*leaves, f.valid), dirs, cfg, **kw)
    weights = torch.linspace(0.5, 1.5, depth.shape[1], dtype=depth.dtype)
    # a loss on both outputs, so the backward gets gradients for the distance and the accumulated weight
    grads = torch.autograd.grad((depth.square() * weights).sum() + (acc * weights.flip(0)).sum(), leaves)
    return depth, acc, grads


@pytest.mark.parametrize("distance", ["paper", "perpendicular"])
@pytest.mark.parametrize("normalize", [False, True])
def test_fused_backward_equals_the_reference_values_and_gradients(distance, normalize):
    # The hand-derived backward (eager here) against autograd through the plain all-rays implementation;
    # 30 rays in chunks of 8 also exercise the padded last chunk.
    f, dirs = hard_field(), rays(30)
    cfg = replace(CFG, distance=distance, normalize_weights=normalize, ray_chunk=8)
    ref = render_and_grads(render_rays_reference, f, dirs, cfg)
    fused = render_and_grads(render_rays, f, dirs, replace(cfg, fused=True), compiled=False)
    assert torch.allclose(fused[0], ref[0], atol=1e-12) and torch.allclose(fused[1], ref[1], atol=1e-12)
    for a, b in zip(fused[2], ref[2], strict=True):
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-10)
    assert ref[2][2].abs().sum() > 0  # the opacities do receive gradient


def test_compiled_fused_render_equals_the_reference():
    # torch.compile of the same two functions in float32 (C++ on this CPU): what render.fused=True runs,
    # against the float64 reference; its error is float32 rounding, as the plain float32 path's is.
    f64, dirs64 = hard_field(), rays(40)
    cfg = replace(CFG, distance="paper", ray_chunk=16)
    ref = render_and_grads(render_rays_reference, f64, dirs64, cfg)
    f32 = GaussianField(*(t.float() for t in f64[:3]), f64.valid)
    fused = render_and_grads(render_rays, f32, dirs64.float(), replace(cfg, fused=True))
    assert torch.allclose(fused[0].double(), ref[0], rtol=1e-6, atol=1e-6)
    for a, b in zip(fused[2], ref[2], strict=True):
        assert (a.double() - b).abs().max() <= 1e-5 * b.abs().max()


def test_fused_render_keeps_no_rays_by_gaussians_tensor_for_backward():
    f = random_field(B=2, N=64)
    leaves = [t.clone().requires_grad_(True) for t in f[:3]]
    dirs = F.normalize(torch.randn(2, 2000, 3) * 0.2 + torch.tensor([0, 0, 1.0]), dim=-1)
    saved = []
    cfg = replace(CFG, ray_chunk=100, fused=True)
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t.numel()) or t, lambda t: t):
        depth, _ = render_rays(GaussianField(*leaves, f.valid), dirs, cfg, compiled=False)
    depth.sum().backward()
    assert max(saved) <= 2 * 2000 * 3


def test_fused_render_needs_the_per_image_order():
    with pytest.raises(ValueError, match="render.order='z'"):
        RenderConfig(fused=True, order="ray")


@pytest.mark.parametrize("distance,order", [("paper", "z"), ("perpendicular", "z"), ("perpendicular", "ray")])
def test_render_gradcheck_through_mu_sigma_alpha(distance, order):
    f = random_field(B=1, N=3, dtype=torch.float64, seed=1)
    dirs = F.normalize(
        torch.randn(1, 4, 3, dtype=torch.float64) * 0.2 + torch.tensor([0, 0, 1.0], dtype=torch.float64),
        dim=-1,
    )
    cfg = replace(CFG, ray_chunk=2, distance=distance, alpha_max=0.999, order=order)
    leaves = [t.clone().requires_grad_(True) for t in f[:3]]

    def fn(m, s, a):
        return render_rays(GaussianField(m, s, a, f.valid), dirs, cfg)[0]

    assert torch.autograd.gradcheck(fn, leaves)


def test_render_loss_gradient_reaches_the_tokenizer_heads():
    torch.manual_seed(0)
    gst = GaussianSpatialTokenizer(
        GSTConfig(mlp_hidden=(16,), opacity_hidden=8, token_dim=16, num_queries=4), 8, (2, 2), 4
    )
    feats = torch.randn(1, 4, 8)
    depth = torch.full((1, 1, 8, 8), 1.0)
    K = torch.tensor([[[8.0, 0, 4], [0, 8.0, 4], [0, 0, 1]]])
    out = gst(feats, depth, K)
    loss, _ = depth_render_loss(out.field, depth * 1.3, K, replace(CFG, distance="perpendicular"))
    loss.backward()
    w_mu = gst.param_head[-1].weight.grad  # rows 0-2 mu, 3-5 sigma
    assert w_mu[:3].abs().sum() > 0 and w_mu[3:6].abs().sum() > 0
    assert gst.opacity_head[-1].weight.grad.abs().sum() > 0


def test_nan_and_zero_depth_give_a_finite_loss_and_gradients():
    f = random_field(B=2, N=6)
    leaves = [t.clone().requires_grad_(True) for t in f[:3]]
    valid = torch.tensor([[True] * 6, [True, False, True, False, True, True]])
    fld = GaussianField(leaves[0] * valid[..., None], leaves[1], leaves[2] * valid, valid)
    K = torch.tensor([[10.0, 0, 4], [0, 10.0, 4], [0, 0, 1]]).expand(2, 3, 3)
    target = torch.full((2, 1, 8, 8), 1.5)
    target[0, 0, :4] = float("nan")
    target[0, 0, 4:, :2] = 0.0
    target[1] = float("inf")
    loss, info = depth_render_loss(fld, target, K, CFG)
    loss.backward()
    assert torch.isfinite(loss) and info["valid"][1].sum() == 0
    assert all(torch.isfinite(t.grad).all() for t in leaves)


def test_ray_subset_samples_only_valid_pixels():
    f = random_field(B=2, N=6)
    K = torch.tensor([[10.0, 0, 4], [0, 10.0, 4], [0, 0, 1]]).expand(2, 3, 3)
    target = torch.full((2, 1, 8, 8), 1.5)
    target[:, :, :6] = 0.0  # 16 valid pixels per image
    g = torch.Generator().manual_seed(0)
    _, info = depth_render_loss(f, target, K, replace(CFG, num_rays=10), generator=g)
    assert info["rendered"].shape == (2, 10) and info["valid"].all()


def test_low_resolution_target_pools_valid_depth_and_rescales_K():
    f = random_field(B=1, N=6)
    K = torch.tensor([[[10.0, 0, 4], [0, 10.0, 4], [0, 0, 1]]])
    target = torch.full((1, 1, 8, 8), 2.0)
    target[0, 0, 0, 0] = 0.0  # ignored by the masked mean
    _, info = depth_render_loss(f, target, K, replace(CFG, target_downsample=4))
    assert info["rendered"].shape == (1, 4) and torch.allclose(info["target"], torch.full((1, 4), 2.0))


def test_rendering_keeps_no_rays_by_gaussians_tensor_for_backward():
    # Memory bound: what autograd saves is O(rays + Gaussians), never O(rays x Gaussians).
    f = random_field(B=2, N=64)
    leaves = [t.clone().requires_grad_(True) for t in f[:3]]
    dirs = F.normalize(torch.randn(2, 2000, 3) * 0.2 + torch.tensor([0, 0, 1.0]), dim=-1)
    saved = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t.numel()) or t, lambda t: t):
        depth, _ = render_rays(GaussianField(*leaves, f.valid), dirs, replace(CFG, ray_chunk=100))
    depth.sum().backward()
    assert max(saved) <= 2 * 2000 * 3  # the ray directions are the largest saved tensor
    assert all(torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0 for t in leaves)


def test_silog_is_finite_when_masked_out_targets_are_nan_or_inf():
    t = torch.tensor([[2.0, float("nan"), 2.0, float("inf")]])
    pred = torch.tensor([[2.0, 1.0, 4.0, 1.0]], requires_grad=True)
    valid = torch.tensor([[True, False, True, False]])
    loss = silog_loss(pred, t, valid, 0.5, 1e-3)
    # hand value over the two valid pixels: d = (0, log 2); mean d^2 - 0.5 (mean d)^2
    d2 = math.log(2.0)
    assert math.isclose(loss.item(), d2**2 / 2 - 0.5 * (d2 / 2) ** 2, rel_tol=1e-6)
    loss.backward()
    assert torch.isfinite(pred.grad).all() and pred.grad[0, 1] == 0 and pred.grad[0, 3] == 0
