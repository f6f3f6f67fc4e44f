"""The ``gstvla_camera_processor`` step: one camera's RGB, depth and K (and pose) at the model resolution,
and the helpers that build the steps of a config.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    ObservationProcessorStep,
    ProcessorStepRegistry,
)

from lerobot_gstvla.keys import (
    DEPTH_SUFFIX,
    CameraKeys,
)
from lerobot_gstvla.model.geometry import resize_intrinsics
from lerobot_gstvla.policy.checks import check_intrinsics, rigid_transforms
from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig, check_pose
from lerobot_gstvla.policy.depth_units import DepthUnitsMixin


@ProcessorStepRegistry.register(name="gstvla_camera_processor")
@dataclass
class GSTVLACameraProcessorStep(DepthUnitsMixin, ObservationProcessorStep):
    """Brings the model camera's RGB, depth and K to the model resolution.

    - K: ``observation.intrinsics.<cam>`` from the data, else the configured constant K (given for
      the image size as stored; lerobot-train takes it from the dataset's ``camera.intrinsics``); no K
      at all is an error.
    - pose (a policy of several cameras): ``observation.extrinsics.<cam>`` (world_from_camera) from the
      data, else the configured constant one; checked to be a rigid transform.
    - depth: LeRobot's ``observation.images.<cam>_depth`` (``observation.depth.<cam>``, an env's plain
      tensor or GST-VLA datasets' former key, is renamed to it), converted to metres: in ``depth_unit`` "auto" each image is read as metres or
      millimetres, whichever puts its median in PLAUSIBLE_MEDIAN_DEPTH_M; a declared "m" or "mm" is
      checked the same way. A sensor that counts other units than mm (``depth_scale`` metres per raw
      unit, a D405's 0.1 mm) is rescaled. 0, negative, non-finite values and LeRobot's decoded invalid
      return (<= LEROBOT_INVALID_DEPTH_M) become 0 (invalid). Too few valid pixels, a median plausible
      in no unit, or one more than DEPTH_SCALE_TOLERANCE x away from the training data's is an error.
    - resize: RGB bilinear (antialiased), depth nearest (no mixed depths at edges), K rescaled. Both
      are centred on pixels (pixel j covers [j, j+1), centre j + 0.5): depth takes the source pixel
      under the target pixel's centre (``nearest-exact``; plain ``nearest`` floors ``j * scale`` and
      shifts depth towards the top-left by up to a source pixel), the frame K is rescaled in.
    """

    camera: str = "front"
    image_size: int = 224
    depth_unit: str = "auto"
    intrinsics: list[list[float]] | None = None
    require_depth: bool = True
    # The pose is read (a policy that fuses its cameras), and its constant value (None: per frame).
    require_pose: bool = False
    extrinsics: list[list[float]] | None = None
    # A camera after the first (a wrist camera): its depth may be mostly out of range (looking past the
    # table, or closer than the sensor's minimum) and its median changes tenfold within an episode, so an
    # image with few valid pixels is no error (its patches are invalid) and no image's median is held
    # against the training data's. The first camera is checked in full.
    sparse_depth: bool = False
    # Metres per raw depth unit of a sensor that does not count millimetres (None: LeRobot's 1 mm).
    depth_scale: float | None = None
    # Median depth (metres) and unit of the first good batch this step processed, kept in the
    # checkpoint: in training that is the training data, so inference on depth of another scale is
    # caught. (LeRobot's dataset statistics are not used: dataset tools can rewrite them in another
    # unit than the frames.)
    reference_median_m: float | None = None
    trained_depth_unit: str | None = None

    def observation(self, obs: dict[str, Any]) -> dict[str, Any]:
        cam = self.camera
        keys = CameraKeys(cam)
        key_img, key_depth, key_k = keys.image, keys.depth, keys.intrinsics
        if key_img not in obs:
            raise KeyError(
                f"{key_img} missing from the observation: the policy reads camera {cam!r} (keys: {sorted(obs)})"
            )
        if keys.depth_tensor in obs and key_depth not in obs:
            obs[key_depth] = obs.pop(keys.depth_tensor)  # an env's plain tensor, or the former dataset key
        img = obs[key_img]  # (B, 3, H, W) in [0, 1]
        B, _, H, W = img.shape
        K = obs.get(key_k)
        if K is None:
            if self.intrinsics is None:
                raise KeyError(
                    f"{key_k} missing and no --policy.intrinsics entry for camera {cam!r} (attach K to a "
                    "dataset with gstvla-intrinsics)"
                )
            K = torch.tensor(self.intrinsics, dtype=torch.float32, device=img.device).expand(B, 3, 3)
        if K.numel() != B * 9:
            raise ValueError(
                f"{key_k}: shape {tuple(K.shape)}; expected (B, 3, 3) or (3, 3) for a batch of {B}"
            )
        K = K.to(torch.float32).reshape(B, 3, 3)
        check_intrinsics(K, key_k if key_k in obs else f"--policy.intrinsics[{cam!r}]", H, W)
        size = (self.image_size, self.image_size)
        if key_depth in obs:
            depth = obs[key_depth].to(torch.float32).reshape(B, 1, *obs[key_depth].shape[-2:])
            if depth.shape[-2:] != (H, W):
                raise ValueError(
                    f"{key_depth} is {tuple(depth.shape[-2:])} but {key_img} is {(H, W)}: sizes must agree "
                    "(GST-VLA needs depth aligned to the colour image, pixel for pixel)"
                )
            depth = self.to_metres(depth, key_depth)
            obs[key_depth] = (
                F.interpolate(depth, size=size, mode="nearest-exact") if size != (H, W) else depth
            )
        elif self.require_depth:
            raise KeyError(
                f"{key_depth} missing (encoder.depth_source='observation'; LeRobot names a depth camera "
                f"<cam>{DEPTH_SUFFIX}); keys: {sorted(obs)}"
            )
        if size != (H, W):
            img = F.interpolate(img, size=size, mode="bilinear", antialias=True, align_corners=False).clamp(
                0, 1
            )
            K = resize_intrinsics(K, (H, W), size)
        obs[key_img], obs[key_k] = img, K
        if self.require_pose:
            obs[keys.pose] = self.pose(obs.get(keys.pose), B, img.device)
        return obs

    def pose(self, T: torch.Tensor | None, B: int, device) -> torch.Tensor:
        """world_from_camera (B, 4, 4) float32: the observation's, else the constant one; a rigid transform."""
        key = CameraKeys(self.camera).pose
        if T is None:
            if self.extrinsics is None:
                raise KeyError(
                    f"{key} missing and no --policy.extrinsics entry for camera {self.camera!r}: this policy "
                    "moves every camera's Gaussians into the first camera's frame, so it needs each camera's "
                    "pose per frame"
                )
            return torch.tensor(self.extrinsics, dtype=torch.float32, device=device).expand(B, 4, 4)
        if T.numel() != B * 16:
            raise ValueError(f"{key}: shape {tuple(T.shape)}; expected (B, 4, 4) for a batch of {B}")
        T = T.to(torch.float32).reshape(B, 4, 4)
        bad = ~rigid_transforms(T)
        if bad.any():  # check_pose names what is wrong with the first bad frame
            i = int(bad.nonzero()[0, 0])
            check_pose(T[i].tolist(), f"{key}[{i}]")
        return T

    def get_config(self) -> dict[str, Any]:
        return {
            "camera": self.camera,
            "image_size": self.image_size,
            "depth_unit": self.depth_unit,
            "intrinsics": self.intrinsics,
            "require_depth": self.require_depth,
            "depth_scale": self.depth_scale,
            "reference_median_m": self.reference_median_m,
            "trained_depth_unit": self.trained_depth_unit,
            "require_pose": self.require_pose,
            "extrinsics": self.extrinsics,
            "sparse_depth": self.sparse_depth,
        }

    def transform_features(self, features):
        obs = features[PipelineFeatureType.OBSERVATION]
        s, keys = self.image_size, CameraKeys(self.camera)
        for key, shape in ((keys.image, (3, s, s)), (keys.depth, (1, s, s))):
            if key in obs:
                obs[key] = PolicyFeature(obs[key].type, shape)
        obs[keys.intrinsics] = PolicyFeature(FeatureType.STATE, (3, 3))
        if self.require_pose:
            obs[keys.pose] = PolicyFeature(FeatureType.STATE, (4, 4))
        return features


def camera_step(
    config: GSTVLAConfig, depth_unit: str | None = None, camera: str | None = None
) -> GSTVLACameraProcessorStep:
    """The camera step of one of the policy's cameras (default: the first): its resolution, constant K
    and pose, and depth unit (``depth_unit`` overrides the config's, for depth already read in another
    unit)."""
    cam = camera or config.camera_name
    return GSTVLACameraProcessorStep(
        camera=cam,
        image_size=config.encoder.image_size,
        depth_unit=depth_unit or config.depth_unit,
        intrinsics=config.intrinsics.get(cam),
        depth_scale=config.depth_scale.get(cam),
        require_depth=config.encoder.depth_source == "observation",
        require_pose=config.fuses_cameras,
        extrinsics=config.extrinsics.get(cam),
        sparse_depth=cam != config.camera_name,
    )


def camera_steps(config: GSTVLAConfig, depth_unit: str | None = None) -> list[GSTVLACameraProcessorStep]:
    """One camera step per camera of the policy, in its order."""
    return [camera_step(config, depth_unit, cam) for cam in config.camera_names]


def camera_inputs(config: GSTVLAConfig, frame: dict, depth_unit: str | None = "m") -> dict[str, torch.Tensor]:
    """The camera steps of the policy's preprocessor on one dataset frame, as a batch of one: every
    camera's RGB, depth, K (and pose, for a policy that fuses its cameras) at the model's resolution. A
    dataset read with ``depth_output_unit="m"`` is in metres (the default here)."""
    keys = [CameraKeys(c) for c in config.camera_names]
    wanted = [k for c in keys for k in (c.image, c.depth, c.intrinsics, c.pose)]
    obs = {k: torch.as_tensor(frame[k])[None] for k in wanted if k in frame}
    for step in camera_steps(config, depth_unit):
        obs = step.observation(obs)
    return obs
