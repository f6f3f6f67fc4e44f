"""Depth-only RGB-D scenes for stage 1: the MuJoCo renderer, the ScanNet / paired layouts and their
converter, the mix with a robot dataset, and a policy that takes L_depth from scene frames only."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from paths import BIN
from PIL import Image
from synthetic_data import REPO_ID, SIZE

from lerobot_gstvla.data.rgbd import (
    FrameFiles,
    load_frame,
    ray_to_z,
    read_intrinsics,
    read_layout,
    scene_count,
    square_crop_resize,
    write_scannet_sequence,
)
from lerobot_gstvla.keys import ACTION, FRAME_ACTION_IS_PAD, OBS_STATE, CameraKeys

KEYS = CameraKeys("front")


def world_points(frame) -> np.ndarray:
    H, W = frame.depth.shape
    v, u = np.mgrid[0:H, 0:W] + 0.5
    cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(frame.K).T * frame.depth[..., None]
    T = frame.world_from_camera
    return (cam @ T[:3, :3].T + T[:3, 3])[frame.depth > 0]


@pytest.fixture(scope="module")
def scenes():
    pytest.importorskip("mujoco")
    from lerobot_gstvla.envs.scenes import render_scene

    return [render_scene(seed, frames=3, height=SIZE, width=SIZE) for seed in (0, 1)]


@pytest.fixture(scope="module")
def scannet_folder(scenes, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("scannet")
    for i, frames in enumerate(scenes):
        write_scannet_sequence(out, f"scene{i:04d}_00", frames)
    return out


def test_rendered_depth_k_and_pose_put_the_floor_and_table_top_on_their_planes(scenes):
    """Back-projected with K and the pose, every pixel lands on or above the floor (z = 0), and most land
    on the floor or the table top, whose height the scene's XML sets: a wrong K, pose or depth tilts
    these planes."""
    import mujoco

    from lerobot_gstvla.envs.scenes import scene_xml

    model = mujoco.MjModel.from_xml_string(scene_xml(np.random.default_rng(0), 45.0))
    top = float(model.geom("table").pos[2] + model.geom("table").size[2])
    for frame in scenes[0]:
        z = world_points(frame)[:, 2]
        assert z.min() > -2e-3
        on_planes = (np.abs(z) < 2e-3) | (np.abs(z - top) < 2e-3)
        assert on_planes.mean() > 0.5
    again = __import__("lerobot_gstvla.envs.scenes", fromlist=["render_scene"]).render_scene(
        0, frames=3, height=SIZE, width=SIZE
    )
    assert all(np.array_equal(a.depth, b.depth) for a, b in zip(again, scenes[0], strict=True))


def test_scannet_layout_round_trip(scenes, scannet_folder):
    seqs = read_layout(scannet_folder, "scannet")
    assert [s.name for s in seqs] == ["scene0000_00", "scene0001_00"]
    assert [len(s.frames) for s in seqs] == [3, 3]
    f = seqs[0].frames[1]
    np.testing.assert_allclose(f.K, scenes[0][1].K, atol=1e-6)
    rgb, depth = load_frame(f, depth_scale=1000.0)
    np.testing.assert_allclose(depth, scenes[0][1].depth, atol=5e-4)  # 1 mm steps
    assert np.abs(rgb.astype(float) - scenes[0][1].rgb).mean() < 4  # JPEG at quality 95


def test_ray_distance_becomes_z_depth():
    K = np.array([[100.0, 0, 2.0], [0, 100.0, 2.0], [0, 0, 1]])
    d = np.full((4, 4), 3.0)
    z = ray_to_z(d, K)
    # pixel (row 1, col 1) has centre (1.5, 1.5): ray (-0.005, -0.005, 1)
    assert z[1, 1] == pytest.approx(3.0 / np.sqrt(1 + 2 * 0.005**2))
    assert z[2, 3] == pytest.approx(3.0 / np.sqrt(1 + 0.015**2 + 0.005**2))


def test_square_crop_and_resize_keep_a_tilted_plane_on_its_plane():
    """A plane z = 1 + 0.5 x seen at 640 x 480, centre-cropped and resized to 64: the resized depth
    back-projected with the returned K satisfies the same plane equation."""
    H, W = 480, 640
    K = np.array([[500.0, 0, 330.0], [0, 500.0, 235.0], [0, 0, 1]])
    v, u = np.mgrid[0:H, 0:W] + 0.5
    x = (u - K[0, 2]) / K[0, 0]  # ray x / z; on the plane z = 1 + 0.5 x z -> z = 1 / (1 - 0.5 x)
    depth = (1.0 / (1.0 - 0.5 * x)).astype(np.float32)
    rgb = np.zeros((H, W, 3), np.uint8)
    _, d2, K2 = square_crop_resize(rgb, depth, K, 64)
    assert d2.shape == (64, 64)
    assert K2[0, 2] == pytest.approx((330.0 - 80) * 64 / 480) and K2[0, 0] == pytest.approx(500 * 64 / 480)
    v2, u2 = np.mgrid[0:64, 0:64] + 0.5
    x2 = (u2 - K2[0, 2]) / K2[0, 0] * d2
    np.testing.assert_allclose(d2, 1 + 0.5 * x2, atol=2e-3)  # nearest-exact: within one source pixel


def test_bad_files_are_errors_that_name_them(tmp_path, scannet_folder):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(scannet_folder / "scene0000_00", bad / "s")
    (bad / "s" / "depth" / "1.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"depth/1\.png"):
        read_layout(bad, "scannet")
    (bad / "s" / "intrinsic" / "intrinsic_depth.txt").write_text("1 2\n3 4\n")
    with pytest.raises(ValueError, match="intrinsic_depth.txt"):
        read_intrinsics(bad / "s" / "intrinsic" / "intrinsic_depth.txt")
    eight_bit = tmp_path / "d8.png"
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(eight_bit)
    f = FrameFiles(scannet_folder / "scene0000_00" / "color" / "0.jpg", eight_bit, np.eye(3))
    with pytest.raises(ValueError, match="16-bit"):
        load_frame(f, 1000.0)
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"not an image")
    with pytest.raises(ValueError, match="cannot read .*broken.jpg"):
        load_frame(FrameFiles(broken, f.depth, np.eye(3)), 1000.0)
    with pytest.raises(ValueError, match="layout"):
        read_layout(scannet_folder, "hdf5")
    one = tmp_path / "one" / "s"
    shutil.copytree(scannet_folder / "scene0000_00", one)
    for i in (1, 2):
        (one / "color" / f"{i}.jpg").unlink()
    with pytest.raises(ValueError, match="at least 2 frames"):  # LeRobot's 1-frame episode statistics differ
        read_layout(one.parent, "scannet")


def test_paired_layout_with_per_frame_intrinsics(tmp_path, scenes):
    seq = tmp_path / "paired" / "room"
    for sub in ("rgb", "depth", "intrinsics"):
        (seq / sub).mkdir(parents=True)
    for i, f in enumerate(scenes[1]):
        Image.fromarray(f.rgb).save(seq / "rgb" / f"frame_{i}.png")
        Image.fromarray(np.round(f.depth * 5000).astype(np.uint16)).save(seq / "depth" / f"frame_{i}.png")
        np.savetxt(seq / "intrinsics" / f"frame_{i}.txt", f.K * [[1], [1], [1]] + np.diag([i, i, 0]))
    (seq_list,) = read_layout(tmp_path / "paired", "paired")
    assert [f.color.name for f in seq_list.frames] == ["frame_0.png", "frame_1.png", "frame_2.png"]
    assert seq_list.frames[2].K[0, 0] == pytest.approx(scenes[1][2].K[0, 0] + 2)
    rgb, depth = load_frame(seq_list.frames[0], depth_scale=5000.0)
    np.testing.assert_array_equal(rgb, scenes[1][0].rgb)  # PNG is lossless
    np.testing.assert_allclose(depth, scenes[1][0].depth, atol=1e-4)


@pytest.fixture(scope="module")
def scene_dataset(scannet_folder, tmp_path_factory, run_cli):
    root = tmp_path_factory.mktemp("scenes_ds") / "scenes"
    out = run_cli(
        [
            BIN / "gstvla-convert-rgbd",
            f"--input={scannet_folder}",
            "--layout=scannet",
            f"--image_size={SIZE}",
            "--dataset.repo_id=local/scenes",
            f"--dataset.root={root}",
        ]
    )
    assert "converted 2 sequences, 6 frames" in out
    return root


def test_converted_scenes_hold_rgb_metric_depth_and_k(scene_dataset, scenes):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/scenes", root=scene_dataset, depth_output_unit="m")
    assert ds.meta.total_episodes == 2 and len(ds) == 6
    assert {k for k in ds.meta.features if k.startswith("observation.")} == {
        KEYS.image,
        KEYS.depth,
        KEYS.intrinsics,
    }
    item = ds[4]  # scene 1, frame 1
    np.testing.assert_allclose(item[KEYS.intrinsics].numpy(), scenes[1][1].K, atol=1e-4)
    np.testing.assert_allclose(item[KEYS.depth][0].numpy(), scenes[1][1].depth, atol=1e-3)
    assert item["task"] == ""


def test_scene_count_makes_the_fraction():
    assert scene_count(300, 0.25) == 100 and scene_count(300, 0.0) == 0 and scene_count(10, 0.5) == 10
    with pytest.raises(ValueError, match="scene_fraction"):
        scene_count(10, 1.0)


@pytest.fixture(scope="module")
def mixed(scene_dataset, synthetic_root, tmp_path_factory, run_cli):
    root = tmp_path_factory.mktemp("mix") / "stage1"
    out = run_cli(
        [
            BIN / "gstvla-mix-rgbd",
            f"--robot.repo_id={REPO_ID}",
            f"--robot.root={synthetic_root}",
            "--scenes.repo_id=local/scenes",
            f"--scenes.root={scene_dataset}",
            "--scene_fraction=0.25",
            "--dataset.repo_id=local/stage1",
            f"--dataset.root={root}",
        ]
    )
    # 24 robot frames; 0.25 asks for 8 scene frames: whole 3-frame scenes, cycling, give 9
    assert "wrote 24 robot + 9 scene frames" in out
    return root


def test_mixed_dataset_flags_scene_frames_and_keeps_the_robot_statistics(mixed, synthetic_root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/stage1", root=mixed, depth_output_unit="m")
    robot = LeRobotDataset(REPO_ID, root=synthetic_root, depth_output_unit="m")
    assert ds.meta.total_episodes == 2 + 3
    flags = np.array([bool(ds[i][FRAME_ACTION_IS_PAD]) for i in range(len(ds))])
    assert (~flags[:24]).all() and flags[24:].all()
    torch.testing.assert_close(ds[5][ACTION], robot[5][ACTION])
    assert torch.isnan(ds[30][ACTION]).all() and torch.isnan(ds[30][OBS_STATE]).all()
    assert ds[30]["task"] == "" and float(ds[30][KEYS.depth].max()) > 0
    for key in (ACTION, OBS_STATE):
        for stat in ("mean", "std", "min", "max"):
            np.testing.assert_allclose(ds.meta.stats[key][stat], robot.meta.stats[key][stat], rtol=1e-6)


@pytest.fixture(scope="module")
def stage1(mixed):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig

    ds = LeRobotDataset(
        "local/stage1",
        root=mixed,
        depth_output_unit="m",
        delta_timestamps={"action": [i / ds_fps(mixed) for i in range(10)]},
    )
    torch.manual_seed(0)
    cfg = GSTVLAConfig.tiny(device="cpu", push_to_hub=False, stage=1)
    cfg.render = replace(cfg.render, num_rays=None)  # no random ray subset: runs are comparable
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    return ds, policy, pre


def ds_fps(root: Path) -> int:
    import json

    return json.loads((root / "meta" / "info.json").read_text())["fps"]


def collate(ds, rows):
    return torch.utils.data.default_collate([ds[i] for i in rows])


def test_scene_frames_give_depth_loss_only_and_leave_the_flow_loss_of_the_robot_frames_unchanged(stage1):
    ds, policy, pre = stage1
    robot_rows, scene_rows = [0, 5, 13, 20], [24, 27, 30, 31]
    torch.manual_seed(1)
    _, robot_only = policy.forward(pre(collate(ds, robot_rows)))
    torch.manual_seed(1)
    _, mixed = policy.forward(pre(collate(ds, robot_rows + scene_rows)))
    # the expert sees the same 4 frames with the same noise and times: the same L_flow
    assert mixed["flow_loss"] == pytest.approx(robot_only["flow_loss"], rel=1e-5)
    assert mixed["depth_loss"] != pytest.approx(robot_only["depth_loss"])  # now over 8 images
    policy.zero_grad()
    loss, scenes_only = policy.forward(pre(collate(ds, scene_rows)))
    loss.backward()
    assert scenes_only["flow_loss"] == 0.0 and scenes_only["depth_loss"] > 0
    named = dict(policy.model.named_parameters())
    assert any(
        p.grad is not None and p.grad.abs().sum() > 0 for n, p in named.items() if n.startswith("gst.")
    )
    assert all(p.grad is None for n, p in named.items() if n.startswith("expert."))


def test_nan_state_and_empty_task_are_accepted_on_scene_frames_only(stage1):
    ds, policy, pre = stage1
    batch = collate(ds, [0, 24])
    pre(batch)  # the scene row's NaN state and empty task pass
    batch = collate(ds, [0, 24])
    batch[OBS_STATE][0] = float("nan")
    with pytest.raises(ValueError, match=r"non-finite values in rows \[0\]"):
        pre(batch)
    batch = collate(ds, [0, 24])
    batch["task"] = ["", ""]
    with pytest.raises(ValueError, match=r"'task' is empty .* frames \[0\]"):
        pre(batch)


def test_depth_errors_by_hand():
    from lerobot_gstvla.analysis.attention import depth_errors

    rendered, target = torch.tensor([1.0, 2.0, 4.0, 9.0]), torch.tensor([1.0, 1.0, 4.0, 0.0])
    valid = target > 0
    abs_rel, delta = depth_errors(rendered, target, valid)
    assert abs_rel == pytest.approx(1 / 3)  # (0 + 1 + 0) / 3; the invalid pixel is left out
    assert delta == pytest.approx(2 / 3)  # ratios 1, 2, 1
