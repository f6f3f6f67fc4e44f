"""LeRobot's depth layout as the data contract: datasets written with LeRobot's own functions for an
RGB-D robot (tests/lerobot_layouts.py) reach the model with the right camera, metric depth and K, and
real-data faults are errors that name the key and the fix."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot_layouts import BOX_MM, TABLE_MM, box_scene, so101_realsense_dataset
from synthetic_data import FPS

import lerobot_policy_gstvla  # noqa: F401
from lerobot_gstvla.data.intrinsics import attach, from_fov
from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig
from lerobot_gstvla.policy.processor_gstvla import GSTVLACameraProcessorStep

H, W = 48, 64
DEPTH = "observation.images.front_depth"
CHUNK = {"action": [i / 30 for i in range(10)]}


@pytest.fixture(scope="module")
def so101(tmp_path_factory):
    """The SO-101 + RealSense recording as LeRobot writes it, with K attached (60 deg vertical fov)."""
    root = tmp_path_factory.mktemp("so101") / "ds"
    so101_realsense_dataset(root, episodes=2, frames=6, height=H, width=W)
    attach(root, "front", from_fov(60.0, H, W))
    return root


def _dataset(root, **kw):
    return LeRobotDataset("local/so101_realsense", root=root, delta_timestamps=CHUNK, **kw)


def _policy(ds, **cfg):
    torch.manual_seed(0)
    config = GSTVLAConfig.tiny(device="cpu", push_to_hub=False, stage=1, **cfg)
    policy = make_policy(config, ds_meta=ds.meta)
    pre, post = make_pre_post_processors(config, dataset_stats=ds.meta.stats)
    return config, policy, pre


def test_a_lerobot_rgbd_recording_trains_with_no_depth_flag(so101):
    ds = _dataset(so101)  # LeRobot's default decoding: millimetres
    assert ds.meta.features[DEPTH]["info"]["depth_unit"] == "mm"
    config, policy, pre = _policy(ds)
    # the depth map is not taken for a second RGB camera, and K comes from the dataset's info
    assert config.camera_name == "front" and config.rgb_camera_keys() == ["observation.images.front"]
    f = 0.5 * H / np.tan(np.radians(30.0))  # (H / 2) / tan(fov / 2) = 41.57 px
    np.testing.assert_allclose(config.intrinsics["front"], [[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
    raw = next(iter(torch.utils.data.DataLoader(ds, batch_size=2)))
    assert raw[DEPTH][0, 0, 0, 0] == pytest.approx(10.0)  # LeRobot's decoded invalid return: 0.01 m in mm
    batch = pre(raw)
    depth = batch[DEPTH]  # (2, 1, 128, 128) metres at the tiny preset's resolution
    _, _, box = box_scene(H, W, 0, 0)
    r, c = (box[0].start + 2) * 128 // H, (box[1].start + 2) * 128 // W  # inside the box of frame 0
    assert depth[0, 0, r, c] == pytest.approx(BOX_MM / 1000, abs=2e-3)  # the codec's step at 0.7 m
    assert depth[0, 0, -1, 0] == pytest.approx(TABLE_MM / 1000, abs=2e-3)
    assert (depth[:, :, : 2 * 128 // H] == 0).all()  # the rows without return are invalid, not 0.01 m
    assert pre.steps[3].trained_depth_unit == "mm" and pre.steps[3].reference_median_m == pytest.approx(
        0.8, abs=2e-3
    )
    loss, terms = policy.forward(batch)
    assert torch.isfinite(loss) and terms["depth_loss"] > 0
    in_metres = pre(
        next(iter(torch.utils.data.DataLoader(_dataset(so101, depth_output_unit="m"), batch_size=2)))
    )
    assert torch.allclose(
        in_metres[DEPTH], depth, atol=1e-3
    )  # depth_output_unit=m: the same (mm are rounded)


def test_a_recording_without_intrinsics_names_gstvla_intrinsics(tmp_path):
    root = tmp_path / "ds"
    so101_realsense_dataset(root, episodes=1, frames=3, height=H, width=W, video=False)
    ds = _dataset(root)
    with pytest.raises(ValueError, match="attach K with gstvla-intrinsics"):
        _policy(ds)
    K = [[41.6, 0, 32], [0, 41.6, 24], [0, 0, 1]]
    config, _, _ = _policy(ds, intrinsics={"front": K})  # --policy.intrinsics still works
    assert config.intrinsics["front"] == K
    with pytest.raises(ValueError, match=r"centre of the 64 x 48 images: K for images of about 640 x 480"):
        _policy(ds, intrinsics={"front": [[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]})


def _features(**visual):
    out = {k: PolicyFeature(FeatureType.VISUAL, s) for k, s in visual.items()}
    out["observation.state"] = PolicyFeature(FeatureType.STATE, (6,))
    return out


def test_a_depth_map_is_never_an_rgb_camera_and_needs_its_rgb():
    cfg = GSTVLAConfig.tiny(device="cpu", intrinsics={"top": [[40.0, 0, 32], [0, 40.0, 24], [0, 0, 1]]})
    cfg.input_features = _features(
        **{"observation.images.top": (3, H, W), "observation.images.front_depth": (1, H, W)}
    )
    with pytest.raises(ValueError, match=r"depth map observation.images.front_depth has no RGB camera"):
        cfg.validate_features()
    cfg.input_features = _features(
        **{
            "observation.images.top": (3, H, W),
            "observation.images.wrist": (3, H, W),
            "observation.images.top_depth": (1, H, W),
        }
    )
    with pytest.raises(ValueError, match=r"""no depth of camera 'wrist'.*--policy.cameras='\["top"\]'"""):
        cfg.validate_features()  # two RGB cameras, and the depth map is not counted as a third
    assert cfg.rgb_camera_keys() == ["observation.images.top", "observation.images.wrist"]


def test_a_dataset_and_a_checkpoint_config_of_the_former_depth_key_keep_loading(tmp_path):
    import synthetic_data as sd

    legacy_key = "observation.depth.front"  # what gstvla-record wrote before it took LeRobot's key
    rename = lambda d: {(legacy_key if k == DEPTH else k): v for k, v in d.items()}  # noqa: E731
    root = tmp_path / "legacy"
    ds = LeRobotDataset.create(
        "local/legacy", fps=FPS, features=rename(sd.features()), root=root, use_videos=False
    )
    rng = np.random.default_rng(0)
    for t in range(4):
        ds.add_frame(rename(sd.frame(rng, 0, t)))
    ds.save_episode()
    ds.finalize()
    chunk = {"action": [i / FPS for i in range(10)]}
    ds = LeRobotDataset("local/legacy", root=root, delta_timestamps=chunk)  # LeRobot's default: mm
    assert legacy_key in ds.meta.features and DEPTH not in ds.meta.features
    with pytest.raises(
        ValueError,
        match=r"""former key .*--rename_map='\{"observation.depth.front": "observation.images.front_depth"\}'""",
    ):
        make_policy(GSTVLAConfig.tiny(device="cpu", push_to_hub=False, stage=1), ds_meta=ds.meta)
    cfg = GSTVLAConfig.tiny(device="cpu", push_to_hub=False, stage=1)
    to_new = {legacy_key: DEPTH}  # what the error says, as lerobot-train applies it
    policy = make_policy(cfg, ds_meta=ds.meta, rename_map=to_new)
    assert DEPTH in cfg.input_features and legacy_key not in cfg.input_features
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    pre.steps[0].rename_map = to_new  # lerobot-train's override of the rename step
    batch = pre(next(iter(torch.utils.data.DataLoader(ds, batch_size=2))))
    assert batch[DEPTH][0, 0, -1, 0] == pytest.approx(0.8)  # the table plane, read from the former key
    assert torch.isfinite(policy.forward(batch)[0])
    old = GSTVLAConfig.tiny(device="cpu", push_to_hub=False, stage=1)
    old.input_features = rename(cfg.input_features)
    old.output_features = cfg.output_features
    old.validate_features()  # a checkpoint's config.json of the former key
    assert DEPTH in old.input_features and legacy_key not in old.input_features


def test_a_d405_counts_tenth_millimetres_and_its_depth_scale_fixes_it(tmp_path):
    root = tmp_path / "d405"
    so101_realsense_dataset(root, episodes=1, frames=4, height=H, width=W, video=False, depth_units_per_mm=10)
    attach(root, "front", from_fov(60.0, H, W), depth_scale=1e-4)
    config, _, pre = _policy(_dataset(root))
    assert config.depth_scale == {"front": 1e-4}
    depth = pre(next(iter(torch.utils.data.DataLoader(_dataset(root), batch_size=1))))[DEPTH]
    assert depth[0, 0, -1, 0] == pytest.approx(TABLE_MM / 1000)  # 8000 raw counts x 0.1 mm
    # a policy trained on a D435 (1 mm) and run on a D405 without its scale sees everything 10 x too far
    d435 = GSTVLACameraProcessorStep(camera="front", image_size=64, intrinsics=config.intrinsics["front"])
    img = torch.rand(1, 3, H, W)
    d435.observation({"observation.images.front": img, DEPTH: torch.full((1, 1, H, W), 800.0)})
    with pytest.raises(ValueError, match=r"10 x the .* D405 counts 0.1 mm.*depth_scale"):
        d435.observation({"observation.images.front": img, DEPTH: torch.full((1, 1, H, W), 8000.0)})


def test_a_depth_map_with_no_return_is_an_error():
    step = GSTVLACameraProcessorStep(
        camera="front", image_size=64, intrinsics=[[40.0, 0, 32], [0, 40.0, 24], [0, 0, 1]]
    )
    img = torch.rand(1, 3, H, W)
    nothing = torch.full((1, 1, H, W), 10.0)  # every pixel LeRobot's decoded invalid return, in mm
    with pytest.raises(
        ValueError, match=r"0.00% valid depth pixels once LeRobot's decoded invalid returns \(0.01 m, 10 mm\)"
    ):
        step.observation({"observation.images.front": img, DEPTH: nothing})


def test_a_policy_of_expert_depth_never_reads_the_observed_depth(so101):
    from dataclasses import replace

    from tiny_models import TINY_DEPTH

    ds = _dataset(so101)
    base = GSTVLAConfig.tiny()
    expert = replace(
        base.encoder,
        depth_source="expert",
        depth_random_init=True,
        depth_config_overrides=TINY_DEPTH,
        depth_input_size=56,
    )
    _, policy, pre = _policy(ds, encoder=expert)
    batch = pre(next(iter(torch.utils.data.DataLoader(ds, batch_size=2))))
    assert DEPTH in batch  # the data has depth (a simulator renders it too) ...
    assert policy._inputs(batch, training=True).depth is None  # ... the model takes the expert's
    _, observed, pre = _policy(ds)
    batch = pre(next(iter(torch.utils.data.DataLoader(ds, batch_size=2))))
    assert torch.equal(observed._inputs(batch, training=True).depth, batch[DEPTH])  # depth_source=observation
