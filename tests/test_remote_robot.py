"""GST-VLA on a robot through LeRobot 0.7.1's remote inference, with depth: ``lerobot-rollout
--inference.type=remote`` on the robot side (an SO-101-shaped robot whose RealSense returns RGB and
uint16 millimetres, with the packed-depth layer of ``--robot.type=so101_follower_packed_depth``), ``gstvla-serve`` on 127.0.0.1, unmodified
LeRobot in between."""

from __future__ import annotations

import os
import subprocess

import numpy as np
import pytest
import torch
from remote_robot import (
    JOINTS,
    TASK,
    Server,
    as_array,
    free_port,
    make_checkpoint,
    rollout_cmd,
    sent_actions,
    server_yaml,
)

import lerobot_policy_gstvla  # noqa: F401
from lerobot_gstvla.data.depth import pack_depth, unpack_depth

ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}


def test_depth_packs_into_rgb_bytes_and_back_exactly():
    mm = np.array([[0, 1234], [65535, 800]], np.uint16)
    packed = pack_depth(mm[..., None])
    # 1234 mm = 4 * 256 + 210; check byte 4 ^ 210 ^ 0xA5 = 115; 0 -> (0, 0, 0xA5)
    assert packed[0, 1].tolist() == [4, 210, 115] and packed[0, 0].tolist() == [0, 0, 165]
    assert packed[1, 0].tolist() == [255, 255, 165]
    every = np.arange(65536, dtype=np.uint16).reshape(256, 256)
    served = (
        torch.from_numpy(pack_depth(every)).permute(2, 0, 1)[None].float().div_(255)
    )  # as the runner does
    assert torch.equal(unpack_depth(served, "k")[0, 0], torch.from_numpy(every.astype(np.float32)))
    metres = np.array([[0.7204, np.nan], [-1.0, 0.0]], np.float32)  # a float camera: metres, no return -> 0
    assert unpack_depth(torch.from_numpy(pack_depth(metres)).permute(2, 0, 1)[None], "k")[0, 0].tolist() == [
        [720.0, 0.0],
        [0.0, 0.0],
    ]


def test_a_lossy_encoding_of_packed_depth_is_an_error_naming_the_flag():
    import io

    from lerobot_layouts import box_scene
    from PIL import Image

    _, depth_mm, _ = box_scene(48, 64, 0, 0)
    packed = pack_depth(depth_mm.astype(np.uint16))
    buf = io.BytesIO()
    Image.fromarray(packed).save(buf, format="JPEG", quality=90)  # what --inference.encoding=jpeg does
    jpeg = np.array(Image.open(buf))
    with pytest.raises(
        ValueError, match=r"front_depth_packed: \d+ of 3072 pixels fail.*--inference.encoding=raw"
    ):
        unpack_depth(torch.from_numpy(jpeg).permute(2, 0, 1)[None], "observation.images.front_depth_packed")


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("remote_robot")
    ckpt = make_checkpoint(tmp)
    port = free_port()
    server = Server(server_yaml(ckpt, port, tmp / "server.yaml"), tmp / "server.log")
    try:
        server.wait_ready()
        yield tmp, ckpt, port, server
    finally:
        server.stop()


def local_chunk(ckpt, n: int) -> np.ndarray:
    """The first n actions GST-VLA computes on this machine for the fake robot's first observation, the
    way lerobot-rollout's local (sync) inference builds the batch."""
    from fake_so101 import FakeSO101RGBD, FakeSO101RGBDConfig
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.utils import prepare_observation_for_inference
    from lerobot.utils.feature_utils import build_dataset_frame, hw_to_dataset_features

    from lerobot_gstvla.policy.modeling_gstvla import GSTVLAPolicy

    robot = FakeSO101RGBD(FakeSO101RGBDConfig())
    features = hw_to_dataset_features(robot.observation_features, "observation")
    frame = build_dataset_frame(features, robot.get_observation(), "observation")
    policy = GSTVLAPolicy.from_pretrained(ckpt).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=ckpt)
    batch = pre(prepare_observation_for_inference(dict(frame), torch.device("cpu"), TASK, "so101_follower"))
    with torch.no_grad():
        chunk = post(policy.predict_action_chunk(batch))
    return chunk[0, :n].double().numpy()


def test_lerobot_rollout_runs_gstvla_remotely_with_depth_and_the_chunk_equals_local(served):
    tmp, ckpt, port, server = served
    log = tmp / "actions.jsonl"
    out = subprocess.run(rollout_cmd(port, log), env=ENV, capture_output=True, text=True, timeout=300)
    text = out.stdout + out.stderr
    assert out.returncode == 0, text[-4000:]
    assert "Remote rollout admitted" in text
    actions = as_array(sent_actions(log))
    assert len(actions) >= 10 and np.isfinite(actions).all(), text[-3000:]
    # until the first chunk arrives LeRobot holds the robot: it resends the measured joints (all 0 here)
    first = int(np.argmax(np.abs(actions).max(axis=1) > 0))
    assert first > 0 and not actions[:first].any()
    n = 5  # one chunk's execution slice (tiny preset: n_action_steps 5)
    np.testing.assert_allclose(actions[first : first + n], local_chunk(ckpt, n), rtol=1e-5, atol=1e-5)


def test_the_shipped_so101_type_is_lerobots_so_follower_with_packed_depth_streams():
    """``--robot.type=so101_follower_packed_depth`` with an aligned RealSense, built by LeRobot's factories
    (nothing connects): LeRobot's SO follower, its features plus the packed stream."""
    from lerobot.robots.so_follower import SOFollower
    from lerobot.robots.utils import make_robot_from_config

    from lerobot_gstvla.robot.packed_depth import SOFollowerPackedDepth, SOFollowerPackedDepthConfig
    from lerobot_gstvla.robot.realsense import AlignedRealSenseCamera, AlignedRealSenseCameraConfig

    cam = AlignedRealSenseCameraConfig("817612070456", fps=30, width=640, height=480, use_depth=True)
    cfg = SOFollowerPackedDepthConfig(port="/dev/ttyACM0", id="my_follower", cameras={"front": cam})
    robot = make_robot_from_config(cfg)
    assert isinstance(robot, SOFollowerPackedDepth) and isinstance(robot, SOFollower)
    assert isinstance(robot.cameras["front"], AlignedRealSenseCamera)
    features = robot.observation_features
    assert features["front"] == (480, 640, 3) and features["front_depth"] == (480, 640, 1)
    assert features["front_depth_packed"] == (480, 640, 3)
    assert [k for k in features if k.endswith(".pos")] == JOINTS
    assert robot.name == SOFollower.name and robot.supports_position_hold  # its calibration files, its hold
