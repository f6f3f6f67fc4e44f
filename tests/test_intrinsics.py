"""``lerobot_gstvla.data.intrinsics`` and ``gstvla-intrinsics``: K from a field of view, OpenCV, ROS and
RealSense files, its rescaling to the stored images, and its place in a real LeRobot dataset's info.json.
Every expected value is worked out by hand in the comments."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from lerobot_layouts import so101_recording
from paths import BIN

from lerobot_gstvla.data.calibration import from_opencv, from_realsense, from_ros_camera_info
from lerobot_gstvla.data.intrinsics import (
    CameraIntrinsics,
    attach,
    from_fov,
    pinhole,
    read_attached,
    rescale_to,
)
from lerobot_gstvla.keys import INFO_DEPTH_SCALE, INFO_INTRINSICS, INFO_INTRINSICS_SOURCE
from lerobot_gstvla.scripts.attach_intrinsics import IntrinsicsConfig, attach_intrinsics
from lerobot_gstvla.scripts.cli_args import LocalDatasetArg

# --- field of view -------------------------------------------------------------------------------------


def test_fov_90_deg_vertical():
    # f = (H / 2) / tan(45 deg) = 240 / 1 = 240; c = (W / 2, H / 2) = (320, 240)
    intr = from_fov(90.0, 480, 640)
    np.testing.assert_allclose(intr.K, [[240, 0, 320], [0, 240, 240], [0, 0, 1]], atol=1e-9)
    assert (intr.height, intr.width) == (480, 640)
    assert intr.source == "fov 90 deg (vertical)"


def test_fov_horizontal_and_diagonal_axes():
    # horizontal: f = (640 / 2) / tan(45 deg) = 320; diagonal: sqrt(640^2 + 480^2) = 800, f = 400
    assert from_fov(90.0, 480, 640, axis="horizontal").K[0, 0] == pytest.approx(320.0)
    assert from_fov(90.0, 480, 640, axis="diagonal").K[1, 1] == pytest.approx(400.0)
    # 60 deg vertical at 360 rows: f = 180 / tan(30 deg) = 180 * sqrt(3) = 311.769...
    assert from_fov(60.0, 360, 640).K[1, 1] == pytest.approx(180.0 * math.sqrt(3.0))
    with pytest.raises(ValueError, match="diagonal"):
        from_fov(90.0, 480, 640, axis="sideways")
    with pytest.raises(ValueError, match=r"\(0, 180\)"):
        from_fov(180.0, 480, 640)


# --- OpenCV --------------------------------------------------------------------------------------------

K_1280 = np.array([[910.5, 0.0, 641.25], [0.0, 909.75, 359.5], [0.0, 0.0, 1.0]])


def _write_opencv(path: Path, matrix_name: str, size_as: str) -> None:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write(matrix_name, K_1280)
    fs.write("distortion_coefficients", np.array([[0.1, -0.05, 0.0, 0.0, 0.01]]))
    if size_as == "width_height":
        fs.write("image_width", 1280)
        fs.write("image_height", 720)
    else:  # cv::Size order: [W, H]
        fs.startWriteStruct("image_size", cv2.FILE_NODE_SEQ)
        fs.write("", 1280)
        fs.write("", 720)
        fs.endWriteStruct()
    fs.release()


@pytest.mark.parametrize(
    "name, matrix_name, size_as",
    [("calib.yaml", "camera_matrix", "width_height"), ("calib.xml", "K", "image_size")],
)
def test_opencv_yaml_and_xml(tmp_path, name, matrix_name, size_as):
    path = tmp_path / name
    _write_opencv(path, matrix_name, size_as)
    intr = from_opencv(path)
    np.testing.assert_array_equal(intr.K, K_1280)
    assert (intr.height, intr.width) == (720, 1280)
    assert intr.source == f"opencv {name} 1280x720"
    assert intr.depth_scale is None


def test_opencv_errors_name_the_file_and_the_fix(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.yaml"):
        from_opencv(tmp_path / "missing.yaml")
    path = tmp_path / "nosize.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", K_1280)
    fs.release()
    with pytest.raises(ValueError, match="image_width and image_height"):
        from_opencv(path)


# --- ROS -----------------------------------------------------------------------------------------------

ROS1_CALIBRATION = """\
image_width: 640
image_height: 480
camera_name: head_camera
camera_matrix:
  rows: 3
  cols: 3
  data: [615.25, 0, 320.5, 0, 615.75, 240.25, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.08, -0.15, 0.001, -0.002, 0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [615.25, 0, 320.5, 0, 0, 615.75, 240.25, 0, 0, 0, 1, 0]
"""

# `ros2 topic echo --once /camera/color/camera_info > camera_info.yaml`
ROS2_ECHO = """\
header:
  stamp:
    sec: 1718000000
    nanosec: 250000000
  frame_id: camera_color_optical_frame
height: 720
width: 1280
distortion_model: plumb_bob
d:
- 0.0
- 0.0
- 0.0
- 0.0
- 0.0
k:
- 910.5
- 0.0
- 641.25
- 0.0
- 909.75
- 359.5
- 0.0
- 0.0
- 1.0
r:
- 1.0
- 0.0
- 0.0
- 0.0
- 1.0
- 0.0
- 0.0
- 0.0
- 1.0
p:
- 910.5
- 0.0
- 641.25
- 0.0
- 0.0
- 909.75
- 359.5
- 0.0
- 0.0
- 0.0
- 1.0
- 0.0
binning_x: 0
binning_y: 0
roi:
  x_offset: 0
  y_offset: 0
  height: 0
  width: 0
  do_rectify: false
---
"""

# `rostopic echo -n 1 /camera/rgb/camera_info` (ROS 1: upper-case D, K, R, P)
ROS1_ECHO = """\
header:
  seq: 12
  stamp:
    secs: 1718000000
    nsecs: 0
  frame_id: "camera_rgb_optical_frame"
height: 480
width: 640
distortion_model: "plumb_bob"
D: [0.0, 0.0, 0.0, 0.0, 0.0]
K: [525.0, 0.0, 319.5, 0.0, 525.0, 239.5, 0.0, 0.0, 1.0]
R: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
P: [525.0, 0.0, 319.5, 0.0, 0.0, 525.0, 239.5, 0.0, 0.0, 0.0, 1.0, 0.0]
binning_x: 0
binning_y: 0
roi:
  x_offset: 0
  y_offset: 0
  height: 0
  width: 0
  do_rectify: False
---
"""


def test_ros1_camera_calibration_file(tmp_path):
    path = tmp_path / "head_camera.yaml"
    path.write_text(ROS1_CALIBRATION)
    intr = from_ros_camera_info(path)
    np.testing.assert_array_equal(intr.K, [[615.25, 0, 320.5], [0, 615.75, 240.25], [0, 0, 1]])
    assert (intr.height, intr.width) == (480, 640)
    assert intr.source == "ros head_camera.yaml 640x480"


def test_ros2_and_ros1_echoed_messages(tmp_path):
    ros2, ros1 = tmp_path / "camera_info.yaml", tmp_path / "rgb_info.yaml"
    ros2.write_text(ROS2_ECHO)
    ros1.write_text(ROS1_ECHO)
    intr = from_ros_camera_info(ros2)
    np.testing.assert_array_equal(intr.K, K_1280)
    assert (intr.height, intr.width) == (720, 1280)
    intr = from_ros_camera_info(ros1)
    np.testing.assert_array_equal(intr.K, [[525, 0, 319.5], [0, 525, 239.5], [0, 0, 1]])
    assert (intr.height, intr.width) == (480, 640)


def test_ros_without_k_names_what_the_file_has(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("width: 640\nheight: 480\nD: [0, 0, 0, 0, 0]\n")
    with pytest.raises(ValueError, match=r"no camera_matrix .* nor K / k.*'D', 'height', 'width'"):
        from_ros_camera_info(path)


# --- RealSense -----------------------------------------------------------------------------------------


def _rs_block(stream: str, w: int, h: int, formats: str, fx: float, fy: float, ppx: float, ppy: float) -> str:
    """One intrinsics block exactly as rs-enumerate-devices' print(rs2_intrinsics) lays it out:
    ``left << setw(14) << "  Width: " << "\\t" << value``, coefficients each after a tab."""

    def line(label: str, value) -> str:
        return f"{label:<14}\t{value}\n"

    fov_x = math.degrees(2 * math.atan(w / (2 * fx)))
    fov_y = math.degrees(2 * math.atan(h / (2 * fy)))
    return (
        f' Intrinsic of "{stream}" / {w}x{h} / {{{formats}}}\n'
        + line("  Width: ", w)
        + line("  Height: ", h)
        + line("  PPX: ", f"{ppx:.15g}")
        + line("  PPY: ", f"{ppy:.15g}")
        + line("  Fx: ", f"{fx:.15g}")
        + line("  Fy: ", f"{fy:.15g}")
        + line("  Distortion: ", "Brown Conrady")
        + f"{'  Coeffs: ':<14}"
        + "\t-0.0551  \t0.0622  \t-0.000396  \t0.00067  \t-0.0196  \n"
        + f"{'  FOV (deg): ':<14}\t{fov_x:.4g} x {fov_y:.4g}\n\n"
    )


def _device_info(name: str, serial: str) -> str:
    rows = [
        ("Name", name),
        ("Serial Number", serial),
        ("Firmware Version", "5.16.0.1"),
        ("Recommended Firmware Version", "5.16.0.1"),
        ("Physical Port", "/sys/devices/pci0000:00/0000:00:14.0/usb2/2-1/2-1:1.0/video4linux/video0"),
        ("Debug Op Code", "15"),
        ("Advanced Mode", "YES"),
        ("Product Id", "0B5B"),
        ("Camera Locked", "YES"),
        ("Usb Type Descriptor", "3.2"),
        ("Product Line", "D400"),
    ]
    return "Device info: \n" + "".join(f"    {k:<30}: \t{v}\n" for k, v in rows) + "\n"


# D405 Color 1280x720: binary-exact values so the halving to 640x360 is exact by hand.
D405_COLOR_720 = (648.4453125, 647.8359375, 645.1875, 362.40625)  # fx, fy, ppx, ppy
D405_COLOR_480 = (388.9921875, 388.6015625, 323.5078125, 241.0234375)
D405_TEXT = (
    _device_info("Intel RealSense D405", "230322270123")
    + "Stream Profiles supported by Stereo Module\n Supported modes:\n"
    + "    STREAM      RESOLUTION       FPS   FORMAT\n"
    + "    Depth        1280x720     @ 30Hz     Z16\n"
    + "    Color        1280x720     @ 30Hz     RGB8\n"
    + "    Color        640x480      @ 30Hz     RGB8\n\n"
    + "Intrinsic Parameters:\n\n"
    + _rs_block("Depth", 640, 480, "Z16", 383.25, 383.25, 318.75, 239.5)
    + _rs_block("Depth", 1280, 720, "Z16", 638.875, 638.875, 637.5, 359.25)
    + _rs_block("Color", 640, 480, "YUYV/RGB8/BGR8/RGBA8/BGRA8/Y16", *D405_COLOR_480)
    + _rs_block("Color", 1280, 720, "YUYV/RGB8/BGR8/RGBA8/BGRA8/Y16", *D405_COLOR_720)
    + "\nExtrinsic Parameters:\n"
    + 'Extrinsic from "Depth"\t  To\t  "Color" :\n'
    + " Rotation Matrix:\n   1            0            0\n   0            1            0\n"
    + "   0            0            1\n\n Translation Vector: 0  0  0  \n\n"
)


def test_realsense_text_picks_the_block_and_d405_depth_scale(tmp_path):
    path = tmp_path / "rs.txt"
    path.write_text(D405_TEXT)
    # stored 640x480: the exact block
    intr = from_realsense(path, "Color", width=640, height=480)
    fx, fy, ppx, ppy = D405_COLOR_480
    np.testing.assert_array_equal(intr.K, [[fx, 0, ppx], [0, fy, ppy], [0, 0, 1]])
    assert (intr.height, intr.width) == (480, 640)
    # a D405 without "Depth Units" in the dump: its default 0.0001 m per unit, said in the source
    assert intr.depth_scale == 1e-4
    assert (
        intr.source
        == "realsense rs.txt Color 640x480 (Intel RealSense D405; D405 default depth units 0.0001 m)"
    )
    # stored 640x360 (16:9): no such block, 640x480 is 4:3, so the 1280x720 one, halved by hand:
    # fx 648.4453125 / 2 = 324.22265625, fy 647.8359375 / 2 = 323.91796875,
    # cx 645.1875 / 2 = 322.59375, cy 362.40625 / 2 = 181.203125
    intr = from_realsense(path, "Color", width=640, height=360)
    assert (intr.width, intr.height) == (1280, 720)
    small = rescale_to(intr, 360, 640)
    np.testing.assert_array_equal(
        small.K, [[324.22265625, 0, 322.59375], [0, 323.91796875, 181.203125], [0, 0, 1]]
    )
    assert small.source.endswith("rescaled to 640x360") and small.depth_scale == 1e-4
    # the depth stream is read as well
    depth = from_realsense(path, "Depth", width=1280, height=720)
    assert depth.K[0, 0] == 638.875 and depth.K[1, 2] == 359.25


def test_realsense_no_matching_block_lists_the_file(tmp_path):
    path = tmp_path / "rs.txt"
    path.write_text(D405_TEXT)
    with pytest.raises(ValueError, match=r'400x400.*"Color" 1280x720, "Color" 640x480, "Depth" 1280x720'):
        from_realsense(path, "Color", width=400, height=400)
    with pytest.raises(ValueError, match=r'stream "Infrared 1".*"Color" 640x480'):
        from_realsense(path, "Infrared 1", width=640, height=480)


def test_realsense_text_depth_units_option(tmp_path):
    # a D435 dump of `rs-enumerate-devices -o -c`: the "Depth Units" row is min... max step default;
    # the default column, 0.001 m, is the sensor's depth units
    options = (
        "Options for Stereo Module\n"
        + f"{' Supported options:':>35}{'min':>10}{' max':>10}{' step':>6}{' default':>10}\n"
        + f"    {'Exposure':<30} : {'1':<5}... {'165000':<12}{'1':<6}{'8500':<10}\n"
        + f"    {'Depth Units':<30} : {'0.0001':<5}... {'0.01':<12}{'1e-06':<6}{'0.001':<10}\n\n"
    )
    path = tmp_path / "d435.txt"
    path.write_text(
        _device_info("Intel RealSense D435", "817612070456")
        + options
        + "Intrinsic Parameters:\n\n"
        + _rs_block("Color", 640, 480, "RGB8", 615.5, 615.25, 320.75, 240.5)
    )
    intr = from_realsense(path, "Color", width=640, height=480)
    assert intr.depth_scale == 0.001
    assert intr.source == "realsense d435.txt Color 640x480 (Intel RealSense D435; Depth Units 0.001 m)"


def test_realsense_sdk_json(tmp_path):
    # json.dump of a pyrealsense2 rs.intrinsics' fields, plus depth_scale and the device name
    path = tmp_path / "color.json"
    sdk = {
        "width": 640,
        "height": 480,
        "ppx": 321.5,
        "ppy": 239.25,
        "fx": 605.0,
        "fy": 604.5,
        "model": "distortion.inverse_brown_conrady",
        "coeffs": [0.0, 0.0, 0.0, 0.0, 0.0],
        "depth_scale": 0.001,
        "name": "Intel RealSense D435",
    }
    path.write_text(json.dumps(sdk))
    intr = from_realsense(path, width=640, height=480)
    np.testing.assert_array_equal(intr.K, [[605.0, 0, 321.5], [0, 604.5, 239.25], [0, 0, 1]])
    assert intr.depth_scale == 0.001
    assert intr.source == "realsense color.json Color 640x480 (Intel RealSense D435; depth_scale 0.001 m)"


# --- rescaling -----------------------------------------------------------------------------------------


def test_rescale_same_aspect_and_other_aspect_is_an_error():
    intr = CameraIntrinsics(K_1280, 720, 1280, "test")
    # 1280x720 -> 320x180: s = 1/4 on both axes
    quarter = rescale_to(intr, 180, 320)
    np.testing.assert_allclose(quarter.K, [[227.625, 0, 160.3125], [0, 227.4375, 89.875], [0, 0, 1]])
    assert rescale_to(intr, 720, 1280) is intr
    with pytest.raises(ValueError, match="K is for 1280x720 but the stored images are 640x480: a crop"):
        rescale_to(intr, 480, 640)


def test_camera_intrinsics_rejects_a_non_pinhole_k():
    with pytest.raises(ValueError, match="not a pinhole"):
        CameraIntrinsics(np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 2]]), 480, 640, "bad")
    with pytest.raises(ValueError, match="3 x 3"):
        CameraIntrinsics(np.eye(4), 480, 640, "bad")


# --- a LeRobot dataset ---------------------------------------------------------------------------------

H, W = 48, 64
REPO_ID = "local/so101"


@pytest.fixture(scope="module")
def so101_dataset(tmp_path_factory) -> Path:
    """An SO-101 recording with a RealSense "front" (tests/lerobot_layouts.py, LeRobot's own functions):
    1 episode of 2 frames of noise at 48x64, depth uint16 millimetres."""
    root = tmp_path_factory.mktemp("so101") / "ds"
    rng = np.random.default_rng(0)
    frames = [
        (rng.integers(0, 256, (H, W, 3), dtype=np.uint8), rng.integers(300, 1500, (H, W))) for _ in range(2)
    ]
    so101_recording(root, [frames], video=False, repo_id=REPO_ID)
    return root


@pytest.fixture
def dataset(so101_dataset, tmp_path) -> Path:
    """A fresh copy of the module's dataset (tests write its info.json)."""
    return Path(shutil.copytree(so101_dataset, tmp_path / "ds"))


def _features(root: Path) -> dict:
    return json.loads((root / "meta" / "info.json").read_text())["features"]


def test_command_attaches_rescaled_k_and_depth_scale(dataset, tmp_path, capsys):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    calib = tmp_path / "calib.yaml"  # calibrated at 640x480; stored 64x48: s = 0.1
    fs = cv2.FileStorage(str(calib), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", pinhole(600.0, 601.0, 320.0, 240.0))
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.release()
    cfg = IntrinsicsConfig(
        dataset=LocalDatasetArg(repo_id=REPO_ID, root=str(dataset)),
        camera="front",
        opencv=str(calib),
        depth_scale=0.001,
    )
    K, source = attach_intrinsics(cfg)
    # fx 600 * 0.1 = 60, fy 601 * 0.1 = 60.1, cx 320 * 0.1 = 32, cy 240 * 0.1 = 24
    expected = [[60.0, 0.0, 32.0], [0.0, 60.1, 24.0], [0.0, 0.0, 1.0]]
    np.testing.assert_allclose(K, expected)
    assert source == "opencv calib.yaml 640x480 rescaled to 64x48"
    # the depth alignment check's line first: random images, depth edges and colour edges everywhere,
    # a flat score map -> "undetermined" (a warning, K still written); then the K line
    check, line = capsys.readouterr().out.strip().splitlines()
    assert check.startswith("front_depth alignment to front: undetermined")
    assert line.startswith(
        "front (64x48): K = [[60, 0, 32], [0, 60.1, 24], [0, 0, 1]] from opencv calib.yaml"
    )
    assert line.endswith("depth_scale 0.001 m per unit")

    features = _features(dataset)
    info = features["observation.images.front"]["info"]
    np.testing.assert_allclose(info[INFO_INTRINSICS], expected)
    assert all(type(v) is float for row in info[INFO_INTRINSICS] for v in row)
    assert info[INFO_INTRINSICS_SOURCE] == source
    assert info["is_depth_map"] is False  # LeRobot's own entries are kept
    depth_info = features["observation.images.front_depth"]["info"]
    assert depth_info[INFO_DEPTH_SCALE] == 0.001 and depth_info["is_depth_map"] is True
    assert read_attached(features, "front") == (K, source)
    assert read_attached(features, "front_depth") is None
    assert not list((dataset / "meta").glob("*.tmp"))

    ds = LeRobotDataset(REPO_ID, root=dataset)  # still a valid dataset, and LeRobot reads K back
    assert ds.meta.features["observation.images.front"]["info"][INFO_INTRINSICS] == K
    item = ds[1]
    assert tuple(item["observation.images.front"].shape) == (3, H, W)
    assert tuple(item["observation.images.front_depth"].shape) == (1, H, W)


def test_fov_and_realsense_at_the_stored_size(dataset, tmp_path):
    root = LocalDatasetArg(repo_id=REPO_ID, root=str(dataset))
    # fov 90 deg vertical at 48x64: f = 24 / tan(45 deg) = 24, c = (32, 24); no rescale
    K, source = attach_intrinsics(IntrinsicsConfig(dataset=root, camera="front", fov=90.0))
    np.testing.assert_allclose(K, [[24, 0, 32], [0, 24, 24], [0, 0, 1]], atol=1e-12)
    assert source == "fov 90 deg (vertical)"
    # the D405 dump: stored 64x48 (4:3) has no exact block; the 640x480 one scaled by 0.1, and the
    # D405's 0.0001 m per unit on the depth feature
    rs = tmp_path / "rs.txt"
    rs.write_text(D405_TEXT)
    K, source = attach_intrinsics(IntrinsicsConfig(dataset=root, camera="front", realsense=str(rs)))
    fx, fy, ppx, ppy = D405_COLOR_480
    np.testing.assert_allclose(K, [[fx / 10, 0, ppx / 10], [0, fy / 10, ppy / 10], [0, 0, 1]])
    assert source == (
        "realsense rs.txt Color 640x480 (Intel RealSense D405; D405 default depth units 0.0001 m) "
        "rescaled to 64x48"
    )
    depth_info = _features(dataset)["observation.images.front_depth"]["info"]
    assert depth_info[INFO_DEPTH_SCALE] == 1e-4


def test_wrong_camera_and_wrong_sources_are_errors(dataset):
    root = LocalDatasetArg(repo_id=REPO_ID, root=str(dataset))
    before = (dataset / "meta" / "info.json").read_text()
    with pytest.raises(KeyError, match=r"camera 'wrist'.*its cameras: \['front'\]"):
        attach_intrinsics(IntrinsicsConfig(dataset=root, camera="wrist", fov=69.4))
    with pytest.raises(ValueError, match="not an RGB camera"):
        attach_intrinsics(IntrinsicsConfig(dataset=root, camera="front_depth", fov=69.4))
    with pytest.raises(ValueError, match="one of --fov, --opencv, --ros, --realsense"):
        attach_intrinsics(IntrinsicsConfig(dataset=root, camera="front"))
    with pytest.raises(ValueError, match="not 2: --fov, --ros were given"):
        attach_intrinsics(IntrinsicsConfig(dataset=root, camera="front", fov=69.4, ros="x.yaml"))
    with pytest.raises(FileNotFoundError, match="meta/info.json: missing"):
        attach(dataset / "nowhere", "front", from_fov(69.4, H, W))
    assert (dataset / "meta" / "info.json").read_text() == before  # nothing written


def test_depth_scale_without_a_depth_feature_is_an_error(dataset):
    path = dataset / "meta" / "info.json"
    info = json.loads(path.read_text())
    del info["features"]["observation.images.front_depth"]
    path.write_text(json.dumps(info, indent=4))
    with pytest.raises(
        ValueError, match=r"no observation.images.front_depth.*\['observation.images.front'\]"
    ):
        attach(dataset, "front", from_fov(69.4, H, W), depth_scale=0.001)
    # without a depth scale it attaches K
    K = attach(dataset, "front", from_fov(69.4, H, W))
    assert read_attached(_features(dataset), "front")[0] == K.tolist()


def test_console_command(run_cli):
    # one subprocess run (the command's start imports lerobot_gstvla, seconds): the entry point exists
    # and draccus' help, built from the dataclass comments, renders
    out = run_cli([BIN / "gstvla-intrinsics", "--help"], timeout=300)
    assert "--realsense" in out and "--depth_scale" in out and "--dataset.root" in out
