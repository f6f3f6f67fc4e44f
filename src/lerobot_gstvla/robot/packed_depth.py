"""Robots whose depth cameras also send their frames packed into RGB images, so that LeRobot 0.7.1's remote
rollout carries them to ``gstvla-serve`` exactly: ``--robot.type=so101_follower_packed_depth`` (and
``so100_follower_packed_depth``), LeRobot's SO follower with every flag it has.

LeRobot's remote rollout declares every camera feature of a robot as an HWC uint8 RGB image and refuses a
depth camera's (H, W, 1) uint16 frame before the first request. :class:`PackedDepthMixin` adds, for each
depth stream ``<cam>_depth`` of the robot, the feature ``<cam>_depth_packed`` (H, W, 3) uint8
(:func:`lerobot_gstvla.data.depth.pack_depth`: high byte, low byte and a check byte of the millimetres). The
server declares that feature; the policy's processor unpacks it to ``observation.images.<cam>_depth`` in
millimetres, bit for bit. Everything else (motors, calibration files, hold, the RGB and the depth map a
recording keeps) is the robot's own::

    lerobot-rollout --strategy.type=base --inference.type=remote --inference.endpoint=tcp/gpu-box:7447 \\
      --inference.deployment=gstvla --inference.semantics=so101-v1 \\
      --robot.type=so101_follower_packed_depth --robot.port=/dev/ttyACM0 --robot.id=my_follower \\
      --robot.cameras='{front: {type: intelrealsense, ..., use_depth: true}}' --task="pick up the cube"

A depth frame the robot does not deliver is an error naming the camera (LeRobot then ends the rollout). A
float frame is read as metres, its non-finite and non-positive pixels as no return (0). The mixin is a
subclass layer, not a wrapper robot: a robot config holding another robot config makes draccus recurse
through LeRobot's robot choices without end.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from lerobot.robots.config import RobotConfig
from lerobot.robots.so_follower import SOFollower, SOFollowerRobotConfig

from lerobot_gstvla.data.depth import pack_depth
from lerobot_gstvla.keys import DEPTH_PACKED_SUFFIX, DEPTH_SUFFIX

PACKED_SUFFIX = DEPTH_PACKED_SUFFIX.removeprefix(DEPTH_SUFFIX)  # "<cam>_depth" -> "<cam>_depth_packed"


def depth_streams(observation_features: dict) -> list[str]:
    """A robot's depth streams: LeRobot names a depth camera's stream ``<cam>_depth``, shape (H, W, 1)."""
    return [
        k
        for k, v in observation_features.items()
        if k.endswith(DEPTH_SUFFIX) and isinstance(v, tuple) and len(v) == 3 and v[2] == 1
    ]


class PackedDepthMixin:
    """Put before a LeRobot robot class: its features and observations, plus ``<cam>_depth_packed``."""

    @property
    def observation_features(self) -> dict:
        features = dict(super().observation_features)
        streams = self._depth_streams(features)
        if not streams:
            raise ValueError(
                f"{self}: no depth stream (a '<cam>{DEPTH_SUFFIX}' feature of shape (H, W, 1); its features: "
                f"{sorted(features)}): enable the camera's depth (a RealSense's use_depth: true), or use the "
                "robot type without _packed_depth"
            )
        for key in streams:
            h, w, _ = features[key]
            features[key + PACKED_SUFFIX] = (h, w, 3)
        return features

    def _depth_streams(self, features: dict | None = None) -> list[str]:
        """The robot's depth streams, found once (its cameras do not change while it runs)."""
        if "_packed_depth_streams" not in self.__dict__:
            self._packed_depth_streams = depth_streams(
                features if features is not None else super().observation_features
            )
        return self._packed_depth_streams

    def get_observation(self) -> dict[str, Any]:
        obs = super().get_observation()
        for key in self._depth_streams():
            if obs.get(key) is None:
                raise KeyError(
                    f"camera {key.removesuffix(DEPTH_SUFFIX)!r} delivered no depth frame ({key} missing from the "
                    f"observation of {self}): check its depth stream"
                )
            obs[key + PACKED_SUFFIX] = pack_depth(obs[key])
        return obs


@RobotConfig.register_subclass("so101_follower_packed_depth")
@RobotConfig.register_subclass("so100_follower_packed_depth")
@dataclass(kw_only=True)
class SOFollowerPackedDepthConfig(SOFollowerRobotConfig):
    """LeRobot's SO-100 / SO-101 follower config, unchanged."""


class SOFollowerPackedDepth(PackedDepthMixin, SOFollower):
    """LeRobot's SO follower (its name, so its calibration files), with packed depth streams."""

    config_class = SOFollowerPackedDepthConfig
