"""``type: intelrealsense_aligned``: LeRobot's RealSense camera with every depth frame re-projected onto the
colour image (the SDK's ``rs.align``), and the colour stream's K.

LeRobot 0.7.1's ``RealSenseCamera`` streams colour and depth at the same size but never aligns them: on
a D435 or D455 the depth imager has its own optics and sits a few centimetres beside the RGB sensor, so
pixel (u, v) of ``<cam>_depth`` is not pixel (u, v) of ``<cam>``, which GST-VLA assumes when it lifts the
RGB pixel with the depth at the same pixel. This camera is that class with one step added: each frameset
passes through ``rs.align(rs.stream.color)`` before LeRobot reads its colour and depth frames, so the depth
lands on the colour pixels (0 where the colour pixel sees nothing the depth imager saw). Every flag of
``intelrealsense`` is unchanged::

    --robot.cameras='{front: {type: intelrealsense_aligned, serial_number_or_name: "817612070456",
                              width: 640, height: 480, fps: 30, use_depth: true}}'

:meth:`AlignedRealSenseCamera.intrinsics` gives K of the colour stream as streamed (the K of the aligned
depth too); ``gstvla-intrinsics --realsense=<rs-enumerate-devices -c dump>`` gives the same K offline.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from lerobot.cameras.configs import CameraConfig
from lerobot.cameras.realsense.camera_realsense import RealSenseCamera
from lerobot.cameras.realsense.configuration_realsense import RealSenseCameraConfig


@CameraConfig.register_subclass("intelrealsense_aligned")
@dataclass
class AlignedRealSenseCameraConfig(RealSenseCameraConfig):
    """LeRobot's RealSense config, unchanged: the depth is aligned to the colour stream."""


class AlignedRealSenseCamera(RealSenseCamera):  # LeRobot finds it by the config's name minus "Config"
    """LeRobot's RealSense camera whose framesets are aligned to the colour stream."""

    def __init__(self, config: AlignedRealSenseCameraConfig):
        super().__init__(config)
        self._align = None

    def align_frameset(self, frameset: Any) -> Any:
        """The frameset with its depth frame re-projected onto the colour image (``rs.align``)."""
        if self._align is None:
            import pyrealsense2 as rs

            self._align = rs.align(rs.stream.color)
        return self._align.process(frameset)

    def _read_from_hardware(self):
        frameset = super()._read_from_hardware()
        return self.align_frameset(frameset) if self.use_depth and self.use_rgb else frameset

    def intrinsics(self) -> np.ndarray:
        """K (3, 3) of the colour stream as streamed, which the aligned depth shares."""
        import pyrealsense2 as rs

        if self.rs_profile is None:
            raise RuntimeError(f"{self}: connect the camera before reading its intrinsics")
        if int(self.config.rotation) != 0:
            raise ValueError(
                f"{self}: rotation {self.config.rotation} changes K; read K without it (this K is the sensor's)"
            )
        i = self.rs_profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        return color_intrinsics_matrix(i)


def color_intrinsics_matrix(intr: Any) -> np.ndarray:
    """An ``rs.intrinsics`` as the pinhole K GST-VLA reads."""
    return np.array([[intr.fx, 0.0, intr.ppx], [0.0, intr.fy, intr.ppy], [0.0, 0.0, 1.0]], dtype=np.float32)
