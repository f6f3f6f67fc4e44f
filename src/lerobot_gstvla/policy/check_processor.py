"""The ``gstvla_observation_check`` step: the policy's input boundary for RGB and state (and depth packed
for LeRobot's remote inference), before anything is resized or normalised.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import torch
from lerobot.processor import (
    ObservationProcessorStep,
    ProcessorStepRegistry,
    TransitionKey,
)
from lerobot.utils.constants import OBS_STATE

from lerobot_gstvla.data.depth import unpack_depth
from lerobot_gstvla.keys import (
    FRAME_ACTION_IS_PAD,
    CameraKeys,
)
from lerobot_gstvla.policy.checks import rows_where


@ProcessorStepRegistry.register(name="gstvla_observation_check")
@dataclass
class GSTVLAObservationCheckStep(ObservationProcessorStep):
    """The policy's input boundary for RGB and state, before anything is resized or normalised.

    - a depth frame packed into an RGB image (``observation.images.<cam>_depth_packed``, how depth crosses
      LeRobot's remote inference: :func:`lerobot_gstvla.data.depth.pack_depth`) is unpacked to
      ``observation.images.<cam>_depth`` in millimetres, exactly, or refused if its check bytes fail;
    - every camera the policy reads is in the observation (a missing one is an error naming it and
      the cameras the policy was trained with: GST-VLA does not act on a partial view);
    - RGB ``observation.images.<cam>``: uint8 becomes float in [0, 1] (its one meaning); float16/64
      become float32; anything else, channels-last layouts, values outside [0, 1] (0-255 floats) and
      non-finite pixels are errors naming the key.
    - ``observation.state``: the width the policy was built for, finite (except on the depth-only scene
      frames of a stage-1 dataset, ``frame.action_is_pad``, which have no robot and NaN state).
    - an empty batch is an error.
    """

    cameras: list[str] = field(default_factory=lambda: ["front"])
    state_dim: int | None = None
    camera: str | None = None  # the one-camera form of a step saved before ``cameras``

    def __post_init__(self):
        if self.camera is not None:
            self.cameras, self.camera = [self.camera], None

    def observation(self, obs: dict[str, Any]) -> dict[str, Any]:
        for cam in self.cameras:  # depth that crossed remote inference as an RGB image
            keys = CameraKeys(cam)
            if keys.depth_packed in obs:
                if keys.depth in obs:
                    raise ValueError(f"both {keys.depth} and {keys.depth_packed} given: send one of them")
                obs[keys.depth] = unpack_depth(obs.pop(keys.depth_packed), keys.depth_packed)
        missing = [c for c in self.cameras if CameraKeys(c).image not in obs]
        if missing:
            raise KeyError(  # no single quotes: KeyError shows its message through repr
                f"camera {missing[0]} ({CameraKeys(missing[0]).image}) is missing from the observation: "
                f"this policy reads the cameras {json.dumps(self.cameras)} and acts only on all of them; "
                f"connect it, map its key with --rename_map, or train a policy with --policy.cameras="
                f"{json.dumps([c for c in self.cameras if c not in missing])} (keys: {json.dumps(sorted(obs))})"
            )
        for cam in self.cameras:
            key = CameraKeys(cam).image
            if key in obs:
                obs[key] = self.check_rgb(obs[key], key)
        if OBS_STATE in obs:
            comp = self.transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
            self.check_state(obs[OBS_STATE], comp.get(FRAME_ACTION_IS_PAD))
        return obs

    def check_rgb(self, img: torch.Tensor, key: str) -> torch.Tensor:
        if img.ndim != 4:
            raise ValueError(f"{key}: expected (B, 3, H, W), got shape {tuple(img.shape)}")
        if img.shape[0] == 0:
            raise ValueError(f"{key}: the batch is empty (batch size 0)")
        if img.shape[1] != 3:
            hint = ": channels-last (B, H, W, 3)? permute to (B, 3, H, W)" if img.shape[-1] == 3 else ""
            raise ValueError(
                f"{key}: expected 3 colour channels in dim 1, got shape {tuple(img.shape)}{hint}"
            )
        if img.dtype == torch.uint8:
            return img.float() / 255.0
        if not img.is_floating_point():
            raise TypeError(f"{key}: dtype {img.dtype}; give uint8 (0-255) or float (0-1) RGB")
        img = img.to(torch.float32) if img.dtype in (torch.float16, torch.float64) else img
        finite = torch.isfinite(img)
        if not finite.all():
            raise ValueError(
                f"{key}: {int((~finite).sum())} non-finite pixel values in images "
                f"{rows_where(~finite.flatten(1).all(1))}; RGB must be finite"
            )
        lo, hi = float(img.min()), float(img.max())
        if lo < -1e-3 or hi > 1 + 1e-3:
            raise ValueError(
                f"{key}: values in [{lo:.4g}, {hi:.4g}]; float RGB must be in [0, 1] "
                f"(divide 0-255 values by 255, or pass uint8)"
            )
        return img

    def check_state(self, state: torch.Tensor, no_robot: torch.Tensor | None = None) -> None:
        if self.state_dim is not None and state.shape[-1] != self.state_dim:
            raise ValueError(
                f"{OBS_STATE}: width {state.shape[-1]} but the policy was trained with "
                f"{self.state_dim} (shape {tuple(state.shape)}); give the same proprioception (gstvla_fetch: "
                "8-D with velocities by default, 4-D positions with --env.state_velocity=false)"
            )
        finite = torch.isfinite(state).reshape(state.shape[0], -1)
        if no_robot is not None:  # rows without a robot are not read (GSTVLAModel.forward)
            finite = finite | no_robot.reshape(state.shape[0], 1).to(device=state.device, dtype=torch.bool)
        if not finite.all():
            rows = rows_where(~finite.all(1))
            raise ValueError(f"{OBS_STATE}: non-finite values in rows {rows}")

    def get_config(self) -> dict[str, Any]:
        return {"cameras": list(self.cameras), "state_dim": self.state_dim}

    def transform_features(self, features):
        return features
