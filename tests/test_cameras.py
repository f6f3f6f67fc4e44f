"""Several cameras (docs/method.md §9): each camera lifted with its own depth and K, the Gaussians moved
into the first camera's frame with the cameras' poses, one token set per frame, LeRobot recordings of
two RGB-D cameras training as they are, and a missing camera an error that names it."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot_layouts import DOWN_LOOKING_CAMERA, two_camera_rgbd_dataset, wrist_pose

import lerobot_policy_gstvla  # noqa: F401
from lerobot_gstvla.data.intrinsics import attach, from_fov
from lerobot_gstvla.model.config import GSTConfig
from lerobot_gstvla.model.geometry import reference_from_cameras, transform_points
from lerobot_gstvla.model.gst import GaussianSpatialTokenizer
from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig

CHUNK = {"action": [i / 30 for i in range(10)]}
H, W = 48, 64


def test_reference_from_cameras_by_hand():
    """inv(world_from_front) @ world_from_wrist against the matrices written out by hand: the front
    camera at (1, 2, 3) turned 90 deg about z, the wrist camera at (1, 2.5, 3) with the front's axes."""
    front = np.array([[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]], np.float32)
    wrist = front.copy()
    wrist[1, 3] = 2.5  # 0.5 m along world y
    poses = reference_from_cameras(torch.tensor(np.stack([front, wrist]))[None])
    np.testing.assert_allclose(poses[0, 0].numpy(), np.eye(4), atol=1e-6)
    # world y is the front camera's x axis (column 0 of R is (0, 1, 0)): the wrist is 0.5 m along front x
    expected = np.eye(4, dtype=np.float32)
    expected[0, 3] = 0.5
    np.testing.assert_allclose(poses[0, 1].numpy(), expected, atol=1e-6)
    np.testing.assert_allclose(poses[0, 1].numpy(), np.linalg.inv(front) @ wrist, atol=1e-6)


def _two_camera_gst(**gst):
    torch.manual_seed(0)
    cfg = GSTConfig(
        mlp_hidden=(16,), opacity_hidden=8, token_dim=32, num_queries=4, learn_offset=False, **gst
    )
    return GaussianSpatialTokenizer(cfg, feature_dim=8, grid=(4, 4), patch_size=16, num_cameras=2)


def test_two_cameras_seeing_the_same_point_give_the_same_reference_mean():
    """A plane 1 m in front of camera A (fx = fy = 160 px, 64 x 64 px, 16 px patches, centroids = patch
    anchors). Camera B sits 0.1 m along A's x and is turned 180 deg about its optical axis: a point at
    A's pixel u is at B's pixel 64 - u + 16 (fx 0.1 / 1 m = 16 px), so A's patch (r, c) and B's patch
    (3 - r, 4 - c) see the same piece of the plane and must give the same reference-frame centroid,
    the hand value Z [(16 c + 8 - 32) / 160, (16 r + 8 - 32) / 160, 1]."""
    gst = _two_camera_gst()
    K = torch.tensor([[160.0, 0, 32], [0, 160.0, 32], [0, 0, 1]]).expand(
        2, 3, 3
    )  # rows: (frame 0, A), (0, B)
    depth = torch.ones(2, 1, 64, 64)
    B_in_A = torch.tensor([[-1.0, 0, 0, 0.1], [0, -1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1]])
    poses = torch.stack([torch.eye(4), B_in_A])[None]  # (1, 2, 4, 4) reference_from_camera
    out = gst(torch.randn(2, 16, 8), depth, K, poses)
    assert out.raw_tokens.shape == (1, 32, 32) and out.raw_mask.all()
    assert out.field.means.shape == (2, 16, 3)  # per camera, own frame
    for r in range(4):
        for c in range(1, 4):
            a, b = 4 * r + c, 16 + 4 * (3 - r) + (4 - c)
            hand = torch.tensor([(16 * c + 8 - 32) / 160, (16 * r + 8 - 32) / 160, 1.0])
            torch.testing.assert_close(out.positions[0, a], hand, atol=1e-5, rtol=0)
            torch.testing.assert_close(out.positions[0, b], hand, atol=1e-5, rtol=0)
    # B's own-frame centroid of that piece is the rotated, shifted one: (-(x - 0.1), -y, z)
    x, y = (16 * 1 + 8 - 32) / 160, (16 * 0 + 8 - 32) / 160
    torch.testing.assert_close(
        out.field.means[1, 4 * 3 + 3], torch.tensor([-(x - 0.1), -y, 1.0]), atol=1e-5, rtol=0
    )


def test_without_poses_each_camera_keeps_its_frame_and_its_embedding():
    """No poses: the positions are the own-frame centroids; the two cameras' tokens of identical views
    differ by exactly the difference of their camera embeddings."""
    gst = _two_camera_gst()
    K = torch.tensor([[160.0, 0, 32], [0, 160.0, 32], [0, 0, 1]]).expand(2, 3, 3)
    features = torch.randn(1, 16, 8).expand(2, 16, 8)  # the same view from both cameras
    out = gst(features, torch.ones(2, 1, 64, 64), K)
    torch.testing.assert_close(out.positions[0, :16], out.positions[0, 16:])
    diff = out.raw_tokens[0, 16:] - out.raw_tokens[0, :16]
    torch.testing.assert_close(
        diff, (gst.camera_embed[1] - gst.camera_embed[0]).expand(16, 32), atol=1e-5, rtol=0
    )
    assert not hasattr(GaussianSpatialTokenizer(gst.cfg, 8, (4, 4), 16), "camera_embed")  # one camera: none
    torch.testing.assert_close(
        transform_points(out.positions[:, :3], torch.eye(4)[None]), out.positions[:, :3]
    )


@pytest.fixture(scope="module")
def two_cameras(tmp_path_factory):
    """The SO-101 recording with two RealSense cameras and their poses, K attached to both."""
    root = tmp_path_factory.mktemp("two_cameras") / "ds"
    two_camera_rgbd_dataset(root, episodes=2, frames=8, height=H, width=W)
    attach(root, "front", from_fov(60.0, H, W))
    attach(root, "wrist", from_fov(80.0, H, W))
    return root


def _policy(root, **cfg):
    ds = LeRobotDataset("local/so101_two_realsense", root=root, delta_timestamps=CHUNK)
    torch.manual_seed(0)
    config = GSTVLAConfig.tiny(device="cpu", push_to_hub=False, stage=1, **cfg)
    policy = make_policy(config, ds_meta=ds.meta)
    pre, _ = make_pre_post_processors(config, dataset_stats=ds.meta.stats)
    return ds, config, policy, pre


def test_a_two_camera_recording_trains_with_both_cameras_fused(two_cameras):
    """By default every RGB camera is read, in dataset order; with both poses in the data the wrist
    camera's Gaussians are moved into the front camera's frame; the tokens are the union of both
    cameras' patches; and 30 steps on the 16 frames lower the training loss."""
    ds, config, policy, pre = _policy(two_cameras)
    assert config.camera_names == ["front", "wrist"] and config.fuses_cameras
    assert policy.model.cfg.num_cameras == 2 and config.architecture()["num_cameras"] == 2
    batch = pre(next(iter(torch.utils.data.DataLoader(ds, batch_size=4))))
    x = policy._inputs(batch, training=True)
    assert x.images.shape == (4, 2, 3, 128, 128) and x.depth.shape == (4, 2, 1, 128, 128)
    # the wrist camera 0.3 m below the front one, 1 cm further along world x per frame (= front x)
    t = batch["frame_index"].reshape(-1)
    expected = torch.stack(
        [torch.tensor(np.linalg.inv(DOWN_LOOKING_CAMERA) @ wrist_pose(int(i))) for i in t]
    ).float()
    torch.testing.assert_close(x.camera_poses[:, 1], expected, atol=1e-5, rtol=0)
    torch.testing.assert_close(x.camera_poses[:, 0], torch.eye(4).expand(4, 4, 4))
    p = policy.model.perceive(x.images, x.intrinsics, x.depth, poses=x.camera_poses)
    n = p.gst.field.means.shape[1]
    assert p.gst.raw_tokens.shape[:2] == (4, 2 * n) and p.depth.shape[0] == 8
    # a valid wrist token's position is its own-frame centroid through the pose
    wrist = p.gst.field.means.reshape(4, 2, n, 3)[:, 1]
    torch.testing.assert_close(
        p.gst.positions[:, n:], transform_points(wrist, x.camera_poses[:, 1]) * p.gst.raw_mask[:, n:, None]
    )
    opt = torch.optim.AdamW([q for q in policy.parameters() if q.requires_grad], lr=1e-3)
    batches = [
        pre(raw) for raw in torch.utils.data.DataLoader(ds, batch_size=8, shuffle=True)
    ]  # decoded once
    losses = []
    policy.train()
    for _ in range(15):
        for b in batches:
            loss, _ = policy.forward(b)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
    assert np.mean(losses[-6:]) < 0.6 * np.mean(losses[:6]), losses


def test_a_missing_camera_is_an_error_naming_it(two_cameras):
    _, config, _, pre = _policy(two_cameras)
    ds = LeRobotDataset("local/so101_two_realsense", root=two_cameras)
    frame = dict(ds[0])
    del frame["observation.images.wrist"]
    with pytest.raises(
        KeyError, match=r'camera wrist \(observation.images.wrist\) is missing.*cameras \["front", "wrist"\]'
    ):
        pre(frame)
    frame = dict(ds[0])
    del frame["observation.extrinsics.wrist"]
    with pytest.raises(KeyError, match="observation.extrinsics.wrist missing"):
        pre(frame)


def test_cameras_without_poses_stay_in_their_frames(two_cameras, tmp_path, caplog):
    """A recording without poses trains each camera in its own frame; --policy.cameras picks and orders
    the cameras; a pose for only one camera fuses nothing and says so."""
    root = tmp_path / "no_poses"
    two_camera_rgbd_dataset(
        root, episodes=1, frames=4, height=H, width=W, poses=False, repo_id="local/so101_two_realsense"
    )
    attach(root, "front", from_fov(60.0, H, W))
    attach(root, "wrist", from_fov(80.0, H, W))
    ds, config, policy, pre = _policy(root)
    assert config.camera_names == ["front", "wrist"] and not config.fuses_cameras
    x = policy._inputs(pre(next(iter(torch.utils.data.DataLoader(ds, batch_size=2)))), training=True)
    assert x.camera_poses is None and torch.isfinite(policy.model(x)[0])
    _, config, policy, _ = _policy(root, cameras=["wrist"])
    assert config.camera_names == ["wrist"] and policy.model.cfg.num_cameras == 1
    with caplog.at_level(logging.WARNING):
        _, config, _, _ = _policy(root, extrinsics={"front": [list(r) for r in DOWN_LOOKING_CAMERA]})
    assert not config.fuses_cameras and "only ['front'] have a pose" in caplog.text
    with pytest.raises(ValueError, match="not a rigid transform"):
        GSTVLAConfig.tiny(extrinsics={"front": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]})


def test_a_camera_after_the_first_may_see_nothing_in_range():
    """A wrist camera looking past the table (1 % of its pixels in range, then none): accepted, its
    out-of-range pixels invalid (0) and the in-range ones in metres, and no median held against the
    training data's; a surface 3 cm away is read in metres; the same images from the first camera are an
    error."""
    from lerobot_gstvla.policy.processor_gstvla import GSTVLACameraProcessorStep

    K = [[40.0, 0, 16], [0, 40.0, 16], [0, 0, 1]]
    depth = torch.zeros(3, 1, 32, 32)
    depth[0, 0, :1, :10] = 150.0  # mm: 10 of 1024 pixels
    depth[2] = 0.03  # metres: a surface 3 cm from the lens, a median no first camera would be read with
    obs = {
        "observation.images.wrist": torch.rand(3, 3, 32, 32),
        "observation.images.wrist_depth": depth,
        "observation.intrinsics.wrist": torch.tensor(K).expand(3, 3, 3),
    }
    wrist = GSTVLACameraProcessorStep(
        camera="wrist", image_size=32, sparse_depth=True, reference_median_m=0.9
    )
    out = wrist.observation(dict(obs))["observation.images.wrist_depth"]
    assert torch.equal(out[0, 0, :1, :10], torch.full((1, 10), 0.15)) and out[0].count_nonzero() == 10
    assert out[1].count_nonzero() == 0 and wrist.reference_median_m == 0.9
    assert torch.equal(out[2], torch.full((1, 32, 32), 0.03))
    front = GSTVLACameraProcessorStep(camera="wrist", image_size=32)
    with pytest.raises(ValueError, match="image 1 has 0.00% valid depth pixels"):
        front.observation(dict(obs))
