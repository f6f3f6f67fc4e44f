"""Pictures of the Gaussian field: projection maths against hand values, the drawn patches, the PNG,
and gstvla-visualize on a checkpoint with a dataset frame and with a live env step."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

import lerobot_policy_gstvla  # noqa: F401  (registers the plugin)
from lerobot_gstvla.analysis.figures import (
    FieldView,
    attention_grid,
    capture,
    draw_gaussians_2d,
    ellipse_axes,
    image_covariances,
    project_points,
    projection_jacobian,
    save_field_figure,
    single_frame_batch,
    top_queries,
    waypoint_positions,
)
from lerobot_gstvla.dacot.schema import DaCoT

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from example_data import REPO_ID, make_dataset  # noqa: E402

K = np.array([[100.0, 0.0, 32.0], [0.0, 120.0, 24.0], [0.0, 0.0, 1.0]])  # a 64 x 48 image, fx != fy


def view_of(means, log_scales, opacities=None, size=(48, 64)) -> FieldView:
    n = len(means)
    return FieldView(
        image=np.zeros((*size, 3), np.float32),
        K=K,
        means=np.asarray(means, float),
        log_scales=np.asarray(log_scales, float),
        valid=np.ones(n, bool),
        opacities=np.full(n, 0.5) if opacities is None else np.asarray(opacities, float),
        grid=(1, n),
        attention=np.full((2, n), 1.0 / n),
    )


def test_gaussian_on_the_optical_axis_projects_to_the_image_centre():
    uv, z = project_points(np.array([[0.0, 0.0, 0.7]]), K)
    assert np.allclose(uv, [[32.0, 24.0]]) and np.allclose(z, [0.7])  # (W / 2, H / 2): centre of the image


def test_fronto_parallel_gaussian_ellipse_axes_are_focal_times_sigma_over_depth():
    z, sx, sy = 0.8, 0.02, 0.01
    cov = image_covariances(np.array([[0.0, 0.0, z]]), np.log([[sx, sy, 0.05]]), K)
    assert np.allclose(
        cov[0], np.diag([(100 * sx / z) ** 2, (120 * sy / z) ** 2])
    )  # sigma_z has no effect on axis
    major, minor, angle = ellipse_axes(cov)
    assert math.isclose(major[0], 100 * sx / z) and math.isclose(minor[0], 120 * sy / z)
    assert math.isclose(abs(angle[0]) % 180, 0.0, abs_tol=1e-9)  # major axis along u


def test_projection_jacobian_matches_finite_differences_off_axis():
    p = np.array([0.12, -0.07, 0.9])
    J = projection_jacobian(p[None], K)[0]
    eps = 1e-6
    numeric = np.stack(
        [
            (project_points((p + eps * e)[None], K)[0][0] - project_points((p - eps * e)[None], K)[0][0])
            / (2 * eps)
            for e in np.eye(3)
        ],
        axis=1,
    )
    assert np.allclose(J, numeric, atol=1e-4)


def test_ellipse_of_a_diagonal_covariance_is_rotated_45_degrees():
    major, minor, angle = ellipse_axes(np.array([[[5.0, 3.0], [3.0, 5.0]]]))
    assert np.allclose([major[0] ** 2, minor[0] ** 2], [8.0, 2.0]) and math.isclose(angle[0] % 180, 45.0)


def test_drawn_ellipse_sits_at_the_projection_with_axes_two_f_sigma_over_z():
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    fig, ax = plt.subplots()
    draw_gaussians_2d(ax, view_of([[0.0, 0.0, 0.5], [0.1, 0.0, 1.0]], np.log([[0.01] * 3, [0.02] * 3])))
    patches = [p for p in ax.patches if isinstance(p, Ellipse)]
    plt.close(fig)
    assert len(patches) == 2
    assert np.allclose(patches[0].center, (32.0, 24.0))
    assert sorted([patches[0].width, patches[0].height]) == pytest.approx(
        [2 * 100 * 0.01 / 0.5, 2 * 120 * 0.01 / 0.5]
    )
    assert np.allclose(patches[1].center, (32.0 + 100 * 0.1, 24.0))


def test_attention_grid_is_row_major_and_the_mean_sums_to_one():
    attn = np.zeros((2, 6))
    attn[0, 1], attn[1, 4] = 1.0, 1.0  # query 0 -> patch (row 0, col 1), query 1 -> patch (row 1, col 1)
    mean, peak = attention_grid(attn, (2, 3), "mean"), attention_grid(attn, (2, 3), "max")
    assert mean.sum() == pytest.approx(1.0) and mean[0, 1] == 0.5 and mean[1, 1] == 0.5
    assert peak[0, 1] == peak[1, 1] == 1.0 and peak.sum() == 2.0
    attn[1, :] = 1 / 6
    assert list(top_queries(attn, 2)) == [0, 1]
    with pytest.raises(ValueError, match="reduce"):
        attention_grid(attn, (2, 3), "sum")


def test_waypoints_are_deltas_from_the_end_effector():
    record = DaCoT(pre_grasp=(0.0, -0.1, 0.0, 0, 0, 0), grasp=(0.01, 0.02, 0.03, 0.1, 0, 0))
    points = waypoint_positions(record, np.array([0.1, 0.2, 0.6]))
    assert list(points) == ["pre_grasp", "grasp"]  # retract absent: not drawn
    assert np.allclose(points["pre_grasp"], [0.1, 0.1, 0.6]) and np.allclose(
        points["grasp"], [0.11, 0.22, 0.63]
    )


def test_png_has_figure_size_times_dpi(tmp_path):
    view = view_of([[0.0, 0.0, 0.5], [0.05, 0.02, 0.6]], np.log([[0.01] * 3, [0.5] * 3]))
    view.cot_text, view.task = "target centroid: (0.00, 0.00, 0.50) m.", "pick"
    view.cot, view.ee_position = DaCoT(centroid=(0.0, 0.0, 0.5)), np.array([0.0, -0.05, 0.5])
    path = save_field_figure(view, tmp_path / "f.png", dpi=50, n_queries=2)
    assert Image.open(path).size == (800, 500)
    # Pins that the Gaussians are drawn, not just a canvas of the right size: the same figure with no
    # valid Gaussian differs from it, and the figure is not one flat colour.
    view.valid = np.zeros(2, bool)
    empty = save_field_figure(view, tmp_path / "empty.png", dpi=50, n_queries=2)
    drawn, blank = (np.asarray(Image.open(p).convert("RGB"), np.int16) for p in (path, empty))
    assert_has_content(drawn)
    assert (np.abs(drawn - blank).max(axis=2) > 30).sum() > 100  # pixels the Gaussians changed


def assert_has_content(pixels: np.ndarray) -> None:
    """A drawn figure: many distinct colours and a spread of intensities (a blank canvas has neither)."""
    assert len(np.unique(pixels.reshape(-1, pixels.shape[-1]), axis=0)) > 50
    assert pixels.std() > 10


# ---- a tiny policy on the examples' dataset -------------------------------------------------------


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig

    root = tmp_path_factory.mktemp("vis")
    ds = make_dataset(root / "data", episodes=1, frames=4)
    torch.manual_seed(0)
    cfg = GSTVLAConfig.tiny(device="cpu", push_to_hub=False, stage=2)
    policy = make_policy(cfg, ds_meta=ds.meta).eval()
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    for part in (policy, pre, post):
        part.save_pretrained(root / "ckpt")
    return root, ds, policy, pre


def test_capture_keeps_the_field_of_the_model_and_the_image_intrinsics(checkpoint):
    _, ds, policy, pre = checkpoint
    frame = ds[1]
    batch = pre(single_frame_batch(frame))
    image = frame["observation.images.front"].permute(1, 2, 0).numpy()
    view = capture(policy, batch, image, ee_position=frame["observation.state"][:3].numpy())
    with torch.no_grad():
        f = policy.model.perceive(
            batch["observation.images.front"],
            batch["observation.intrinsics.front"],
            batch["observation.images.front_depth"],
        ).gst.field
    assert np.allclose(view.means, f.means[0].numpy()) and np.array_equal(view.valid, f.valid[0].numpy())
    assert view.grid == (8, 8) and view.attention.shape == (32, 64)
    assert np.allclose(view.attention.sum(axis=1), 1.0, atol=1e-5)  # every query's weights over the patches
    assert np.allclose(view.K, frame["observation.intrinsics.front"].numpy())  # stored size = model size here
    big = capture(policy, batch, np.kron(image, np.ones((2, 2, 1))))  # the same camera at twice the size
    assert np.allclose(big.K[:2], 2 * view.K[:2]) and view.cot_text == policy.last_cot[0]


def run_cli(monkeypatch, *args):
    from lerobot_gstvla.scripts import visualize

    monkeypatch.setattr(sys, "argv", ["gstvla-visualize", *args])
    return visualize.main()


def test_cli_draws_a_dataset_frame(checkpoint, monkeypatch, tmp_path):
    root = checkpoint[0]
    out = tmp_path / "field.png"
    run_cli(
        monkeypatch,
        f"--policy.path={root / 'ckpt'}",
        f"--dataset.repo_id={REPO_ID}",
        f"--dataset.root={root / 'data'}",
        "--frame=2",
        f"--out={out}",
        "--dpi=40",
    )
    assert Image.open(out).size == (640, 400)
    assert_has_content(np.asarray(Image.open(out).convert("RGB"), np.int16))  # panels drawn, not blank


def test_cli_errors_name_the_fix(checkpoint, monkeypatch, tmp_path):
    ckpt = f"--policy.path={checkpoint[0] / 'ckpt'}"
    with pytest.raises(ValueError, match="exactly one source"):
        run_cli(monkeypatch, ckpt)
    with pytest.raises(IndexError, match="--frame=99"):
        run_cli(
            monkeypatch,
            ckpt,
            f"--dataset.repo_id={REPO_ID}",
            f"--dataset.root={checkpoint[0] / 'data'}",
            "--frame=99",
            f"--out={tmp_path / 'x.png'}",
        )


def test_cli_rerun_without_the_sdk_says_how_to_install_it(checkpoint, monkeypatch, tmp_path):
    try:
        import rerun  # noqa: F401

        pytest.skip("rerun is installed")
    except ImportError:
        pass
    with pytest.raises(SystemExit, match="rerun-sdk"):
        run_cli(
            monkeypatch,
            f"--policy.path={checkpoint[0] / 'ckpt'}",
            f"--dataset.repo_id={REPO_ID}",
            f"--dataset.root={checkpoint[0] / 'data'}",
            "--rerun=true",
            f"--out={tmp_path / 'x.png'}",
        )


def test_cli_draws_a_live_fetch_step(monkeypatch, tmp_path):
    pytest.importorskip("mujoco")
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig
    from lerobot_gstvla.policy.modeling_gstvla import GSTVLAPolicy

    cfg = GSTVLAConfig.tiny(device="cpu", push_to_hub=False)
    cfg.input_features = {
        "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 96, 96)),
        "observation.images.front_depth": PolicyFeature(FeatureType.VISUAL, (1, 96, 96)),
        "observation.intrinsics.front": PolicyFeature(FeatureType.STATE, (3, 3)),
        "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
    }
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
    stats = {
        "observation.state": {"mean": np.zeros(8), "std": np.ones(8)},
        "action": {"mean": np.zeros(4), "std": np.ones(4)},
    }
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    for part in (GSTVLAPolicy(cfg), pre, post):
        part.save_pretrained(tmp_path / "ckpt")
    out = tmp_path / "live.png"
    monkeypatch.setenv("MUJOCO_GL", "egl")
    run_cli(
        monkeypatch,
        f"--policy.path={tmp_path / 'ckpt'}",
        "--env.type=gstvla_fetch",
        "--env.task=pick_place",
        "--env.observation_height=96",
        "--env.observation_width=96",
        "--seed=0",
        f"--out={out}",
        "--dpi=30",
    )
    assert Image.open(out).size == (480, 300)
    assert_has_content(np.asarray(Image.open(out).convert("RGB"), np.int16))  # panels drawn, not blank
