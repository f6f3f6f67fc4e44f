"""``type: intelrealsense_aligned`` without a camera: pyrealsense2's own software device stands in for the
hardware (a depth and a colour sensor with known intrinsics and a known depth-to-colour extrinsic), its
frames go through the SDK's syncer and LeRobot's RealSense read loop, and the SDK's ``rs.align`` puts the
depth on the colour pixels that the geometry predicts."""

from __future__ import annotations

import threading
import time

import numpy as np
import pyrealsense2 as rs  # the [robot] extra
import pytest

import lerobot_policy_gstvla  # noqa: F401
from lerobot_gstvla.robot.realsense import AlignedRealSenseCamera, color_intrinsics_matrix

W, H, F, CX, CY = 64, 48, 60.0, 32.0, 24.0
BASELINE_M = 0.05  # the colour sensor 5 cm along +x of the depth imager
TABLE_MM, BOX_MM = 2000, 1000
BOX = (slice(20, 28), slice(20, 28))


def intrinsics():
    i = rs.intrinsics()
    i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = W, H, F, F, CX, CY
    i.model, i.coeffs = rs.distortion.none, [0.0] * 5
    return i


class SoftwareRealSense:
    """A software device with a depth (z16) and a colour (rgb8) sensor started into one syncer, which
    pushes the same scene every 30 ms: a table at 2 m, a box at 1 m over depth pixels BOX."""

    def __init__(self):
        self.device = rs.software_device()
        self.depth_sensor, self.color_sensor = (
            self.device.add_sensor("Depth"),
            self.device.add_sensor("Color"),
        )
        self.depth_profile = self.depth_sensor.add_video_stream(
            self._stream(rs.stream.depth, 0, 2, rs.format.z16)
        )
        self.color_profile = self.color_sensor.add_video_stream(
            self._stream(rs.stream.color, 1, 3, rs.format.rgb8)
        )
        self.depth_sensor.add_read_only_option(rs.option.depth_units, 0.001)
        e = rs.extrinsics()
        e.rotation, e.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [BASELINE_M, 0, 0]
        self.depth_profile.register_extrinsics_to(self.color_profile, e)
        self.syncer = rs.syncer()
        for sensor, profile in (
            (self.depth_sensor, self.depth_profile),
            (self.color_sensor, self.color_profile),
        ):
            sensor.open(profile)
            sensor.start(self.syncer)
        self.depth = np.full((H, W), TABLE_MM, np.uint16)
        self.depth[BOX] = BOX_MM
        self.color = np.full((H, W, 3), 90, np.uint8)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    @staticmethod
    def _stream(kind, uid, bpp, fmt):
        v = rs.video_stream()
        v.type, v.index, v.uid, v.width, v.height, v.fps, v.bpp, v.fmt = kind, 0, uid, W, H, 30, bpp, fmt
        v.intrinsics = intrinsics()
        return v

    def _push(self, sensor, profile, array, bpp, n):
        frame = rs.software_video_frame()
        frame.pixels, frame.stride, frame.bpp = array.tobytes(), W * bpp, bpp
        frame.timestamp, frame.domain, frame.frame_number = n * 30.0, rs.timestamp_domain.hardware_clock, n
        frame.profile = profile.as_video_stream_profile()
        sensor.on_video_frame(frame)

    def _run(self):
        n = 0
        while not self.stop.is_set():
            self._push(self.depth_sensor, self.depth_profile, self.depth, 2, n)
            self._push(self.color_sensor, self.color_profile, self.color, 3, n)
            n += 1
            time.sleep(0.03)

    def close(self):
        self.stop.set()
        self.thread.join(timeout=5)


@pytest.fixture()
def device():
    dev = SoftwareRealSense()
    yield dev
    dev.close()


def test_lerobot_finds_the_aligned_realsense_type():
    from lerobot.cameras.utils import make_cameras_from_configs

    from lerobot_gstvla.robot.realsense import AlignedRealSenseCameraConfig

    cfg = AlignedRealSenseCameraConfig("123456789", fps=30, width=W, height=H, use_depth=True)
    assert cfg.type == "intelrealsense_aligned"
    (camera,) = make_cameras_from_configs({"front": cfg}).values()
    assert isinstance(camera, AlignedRealSenseCamera)


def test_depth_lands_on_the_colour_pixels_the_geometry_predicts(device):
    from lerobot_gstvla.robot.realsense import AlignedRealSenseCameraConfig

    camera = AlignedRealSenseCamera(
        AlignedRealSenseCameraConfig("123456789", fps=30, width=W, height=H, use_depth=True)
    )
    # connect() would start rs.pipeline on a USB device; the software device's syncer has the same
    # try_wait_for_frames, so LeRobot's own read loop runs on it
    camera.rs_pipeline, camera.rs_profile = device.syncer, object()
    camera._start_read_thread()
    try:
        depth = camera.read_latest_depth(max_age_ms=2000) if _wait(camera) else None
        rgb = camera.read_latest(max_age_ms=2000)
    finally:
        camera._stop_read_thread()
        camera.rs_pipeline = camera.rs_profile = None
    assert depth.shape == (H, W, 1) and depth.dtype == np.uint16 and rgb.shape == (H, W, 3)
    d = depth[..., 0]
    # a depth pixel u at Z metres lands on colour column u + F * BASELINE / Z: the box (1 m) 3 px to the
    # right (columns 20-27 -> 23-30, rows unchanged), the table (2 m) 1.5 px
    cols, rows = np.where((d == BOX_MM).any(0))[0], np.where((d == BOX_MM).any(1))[0]
    assert (cols.min(), cols.max(), rows.min(), rows.max()) == (23, 30, 20, 27)
    table = d[:, 40:60]  # a 1.5 px shift leaves every other colour column without a depth pixel (0)
    assert set(np.unique(table)) == {0, TABLE_MM} and (table == TABLE_MM).mean() >= 0.45
    # without alignment the box stays where the depth imager saw it
    raw = np.asanyarray(device.syncer.wait_for_frames(2000).get_depth_frame().get_data())
    assert np.where((raw == BOX_MM).any(0))[0].min() == 20


def _wait(camera, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while camera.latest_depth_frame is None and time.monotonic() < deadline:
        time.sleep(0.02)
    return camera.latest_depth_frame is not None


def test_k_of_the_colour_stream(device):
    K = color_intrinsics_matrix(device.color_profile.as_video_stream_profile().get_intrinsics())
    np.testing.assert_allclose(K, [[F, 0, CX], [0, F, CY], [0, 0, 1]])
