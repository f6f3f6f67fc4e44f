"""An SO-101 follower with a RealSense ``camera`` (``front``; ``use_depth: true``) without the hardware, the one thing
the robot tests stand in for. ``--robot.type=fake_so101_rgbd`` (registered on import; with the
package's packed-depth layer ``fake_so101_rgbd_packed_depth``, as ``so101_follower_packed_depth`` is
LeRobot's SO follower with it) returns what
``SOFollower.get_observation()`` returns, ``<motor>.pos`` floats, ``front`` RGB uint8 (H, W, 3) and
``front_depth`` uint16 millimetres (H, W, 1), of the box scene of :mod:`lerobot_layouts` (the same frame on
every tick: its joints are the last command); each command it receives and each observation it gives
(its tick and fault) is appended to ``log`` as one JSON line. A fault from tick ``fault_tick`` on:

- ``missing``: no ``front_depth`` in the observation;
- ``zero``: every depth pixel 0 (no return);
- ``nan``: a float32 frame of NaN (a camera that gives metres);
- ``stop``: the camera stops delivering (LeRobot's cameras then raise ``TimeoutError``).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import numpy as np
from lerobot.robots.config import RobotConfig
from lerobot.robots.robot import Robot
from lerobot_layouts import SO101_MOTORS, box_scene

from lerobot_gstvla.robot.packed_depth import PackedDepthMixin

FAULTS = ("", "missing", "zero", "nan", "stop")


@RobotConfig.register_subclass("fake_so101_rgbd")
@dataclass(kw_only=True)
class FakeSO101RGBDConfig(RobotConfig):
    log: str = ""
    camera: str = "front"
    height: int = 48
    width: int = 64
    fault: str = ""
    fault_tick: int = 0

    def __post_init__(self):
        super().__post_init__()
        if self.fault not in FAULTS:
            raise ValueError(f"fault {self.fault!r}: one of {FAULTS}")


class FakeSO101RGBD(Robot):
    config_class = FakeSO101RGBDConfig
    name = "so101_follower"
    supports_position_hold = True

    def __init__(self, config: FakeSO101RGBDConfig):
        super().__init__(config)
        self.config = config
        self.connected = False
        self.ticks = 0
        self.q = {f"{m}.pos": 0.0 for m in SO101_MOTORS}
        self.rgb, depth_mm, _ = box_scene(config.height, config.width, 0, 0)
        self.depth = depth_mm.astype(np.uint16)[..., None]

    @property
    def observation_features(self) -> dict:
        h, w = self.config.height, self.config.width
        cam = self.config.camera
        return {**dict.fromkeys(self.q, float), cam: (h, w, 3), f"{cam}_depth": (h, w, 1)}

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(self.q, float)

    @property
    def is_connected(self) -> bool:
        return self.connected

    def connect(self, calibrate: bool = True) -> None:
        self.connected = True

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def get_observation(self) -> dict:
        fault = self.config.fault if self.ticks >= self.config.fault_tick else ""
        self.ticks += 1
        self._log({"obs": self.ticks - 1, "fault": fault})
        cam = self.config.camera
        obs = {**self.q, cam: self.rgb.copy(), f"{cam}_depth": self.depth.copy()}
        if fault == "missing":
            del obs[f"{cam}_depth"]
        elif fault == "zero":
            obs[f"{cam}_depth"][:] = 0
        elif fault == "nan":
            obs[f"{cam}_depth"] = np.full(self.depth.shape, np.nan, np.float32)
        elif fault == "stop":
            raise TimeoutError(f"{cam}: timed out waiting for a depth frame after 500 ms")
        return obs

    def send_action(self, action: dict) -> dict:
        self.q = {k: float(action[k]) for k in self.q}
        self._log(self.q)
        return dict(self.q)

    def _log(self, entry: dict) -> None:
        if self.config.log:
            with open(self.config.log, "a") as f:
                f.write(json.dumps({"t": time.monotonic(), **entry}) + "\n")

    def disconnect(self) -> None:
        self.connected = False


@RobotConfig.register_subclass("fake_so101_rgbd_packed_depth")
@dataclass(kw_only=True)
class FakeSO101RGBDPackedDepthConfig(FakeSO101RGBDConfig):
    pass


class FakeSO101RGBDPackedDepth(PackedDepthMixin, FakeSO101RGBD):
    """The fake SO-101 with the package's packed-depth layer, as ``so101_follower_packed_depth`` is LeRobot's
    SO follower with it."""

    config_class = FakeSO101RGBDPackedDepthConfig
