"""Pre- and post-processing pipelines of the ``gstvla`` policy.

Pre:  rename_observations -> to_batch -> gstvla_observation_check (every camera there; RGB dtype,
      layout, range and finiteness; state width and finiteness) -> gstvla_camera, one per camera
      (intrinsics and pose checked, depth unit and validity, resize to the model resolution with K
      rescaled) -> gstvla_text (instruction and DA-CoT
      target tokens) -> device -> normalizer (observation.state and action only)
Post: unnormalizer -> cpu

LeRobot's four standard steps keep their registry names (lerobot-train and lerobot-eval pass
overrides to them). Intrinsics, depth and DA-CoT vectors are never normalised: the normalizer is
restricted to ``observation.state`` (and actions). The text step stores its tokenizer as
``tokenizer.json`` text inside ``policy_preprocessor.json``, so a checkpoint reloads offline and a
Hub push (which uploads only json / safetensors files) carries it.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    TransitionKey,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from tokenizers import Tokenizer
from transformers import PreTrainedTokenizerFast

from .configuration_gstvla import MAX_PRINCIPAL_POINT_OFFSET, GSTVLAConfig, check_pose
from .depth import INVALID_RETURN_MM, LEROBOT_INVALID_DEPTH_M, MM_PER_M, unpack_depth
from .keys import (
    DEPTH_SUFFIX,
    FRAME_ACTION_IS_PAD,
    NORMALIZED_OBSERVATION_KEYS,
    OBS_DACOT,
    OBS_DACOT_MASK,
    OBS_DACOT_TOKENS,
    OBS_DACOT_VALID,
    CameraKeys,
)
from .model.config import ReasoningConfig
from .model.geometry import resize_intrinsics, valid_depth_mask
from .model.text import build_tokenizer, encode_dacot, encode_instructions

# Plausible median depth of a scene seen by a manipulation camera (metres). Its range read as millimetres
# (40-20000) does not overlap it, so "auto" tells the two units apart from the values; a median in
# neither is depth in the wrong unit or scale, an error rather than a silent 1000x.
PLAUSIBLE_MEDIAN_DEPTH_M = (0.04, 20.0)
# A camera after the first (a wrist camera) can look at a surface a few centimetres away: its median may be
# as low as this in metres (in millimetres the bound stays 40 mm, so the two ranges still do not overlap).
SPARSE_MIN_MEDIAN_DEPTH_M = 0.005
# LeRobot treats integer depth as millimetres (lerobot.configs.video.infer_depth_unit).
LEROBOT_RAW_DEPTH_M = 1e-3
# Depth that carries geometry: at least this share of an image's pixels valid (finite, > 0) ...
MIN_VALID_DEPTH_FRACTION = 0.05
# ... and a median within this factor of the median depth of the data the policy was trained on:
# a depth stream in the wrong scale (x10, x0.1) is caught although its median is a plausible distance.
DEPTH_SCALE_TOLERANCE = 4.0
# Fields of the text step's saved config before it stored the whole reasoning config.
LEGACY_TEXT_FIELDS = ("max_instruction_tokens", "max_cot_tokens", "thoughts", "cot_decimals", "use_cot")
# DA-CoT target values are metres and unit vectors; anything larger is a corrupt annotation.
DACOT_MAX_ABS = 10.0


def rigid_transforms(T: torch.Tensor) -> torch.Tensor:
    """(B,) which of the poses T (B, 4, 4) pass check_pose: finite, last row 0 0 0 1, R orthonormal with
    det +1 (to 1e-3), in one batched test."""
    R = T[:, :3, :3].double()
    last = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=R.dtype, device=T.device)
    eye = torch.eye(3, dtype=R.dtype, device=T.device)
    finite = torch.isfinite(T).flatten(1).all(1)
    R = torch.where(finite[:, None, None], R, eye)  # non-finite rows fail on finiteness alone
    orthonormal = (R @ R.transpose(1, 2) - eye).abs().flatten(1).amax(1) <= 1e-3
    bottom = (T[:, 3].double() - last).abs().amax(1) <= 1e-6
    return finite & bottom & orthonormal & (torch.linalg.det(R) >= 0)


def _rows(mask: torch.Tensor) -> list[int]:
    return [int(i) for i in torch.nonzero(mask).flatten().tolist()]


def require_valid(valid: torch.Tensor, key: str, which: str, meaning: str) -> None:
    """Every image of ``valid`` (B, 1, H, W) has at least MIN_VALID_DEPTH_FRACTION valid pixels, else an
    error naming the image, the share, ``which`` pixels count and what it means."""
    frac = valid.flatten(1).float().mean(1)
    if (frac < MIN_VALID_DEPTH_FRACTION).any():
        i = int(frac.argmin())
        raise ValueError(
            f"{key}: image {i} has {100 * frac[i]:.2f}% valid depth pixels {which} (at least "
            f"{100 * MIN_VALID_DEPTH_FRACTION:.0f}% needed): {meaning}"
        )


def check_intrinsics(K: torch.Tensor, key: str, height: int, width: int) -> None:
    """K (B, 3, 3) of images of (height, width) pixels: finite, fx != 0 (negative for a left-right
    mirrored image: LeRobot's LIBERO orientation), fy > 0, last row [0, 0, 1], nothing below the diagonal
    (a transposed K has cx, cy there), principal point inside the image and near its centre."""
    fix = "give the pinhole K of the image as stored: [[fx, s, cx], [0, fy, cy], [0, 0, 1]] in pixels"
    if not torch.isfinite(K).all():
        rows = _rows(~torch.isfinite(K).flatten(1).all(1))
        raise ValueError(f"{key}: K has non-finite entries in rows {rows}; {fix}")
    if (K[:, 0, 0] == 0).any() or (K[:, 1, 1] <= 0).any():
        raise ValueError(
            f"{key}: focal lengths must be fx != 0 (< 0 for a mirrored image) and fy > 0, got fx={K[:, 0, 0].tolist()}, "
            f"fy={K[:, 1, 1].tolist()}; {fix}"
        )
    lower = torch.stack([K[:, 1, 0], K[:, 2, 0], K[:, 2, 1]], -1)
    if lower.abs().max() > 1e-6 or (K[:, 2, 2] - 1).abs().max() > 1e-6:
        raise ValueError(
            f"{key}: K must be upper triangular with last row [0, 0, 1], got {K[0].tolist()} "
            f"(a transposed K?); {fix}"
        )
    cx, cy = K[:, 0, 2], K[:, 1, 2]
    if (cx < 0).any() or (cx > width).any() or (cy < 0).any() or (cy > height).any():
        raise ValueError(
            f"{key}: principal point (cx, cy) = ({cx.tolist()}, {cy.tolist()}) lies outside the "
            f"{width} x {height} image: K of another resolution? {fix}"
        )
    off = torch.maximum((cx - width / 2).abs() / width, (cy - height / 2).abs() / height)
    if (off > MAX_PRINCIPAL_POINT_OFFSET).any():
        i = int(off.argmax())
        raise ValueError(
            f"{key}: principal point (cx, cy) = ({float(cx[i]):.1f}, {float(cy[i]):.1f}) is far from the "
            f"centre of the {width} x {height} images: K for images of about {2 * float(cx[i]):.0f} x "
            f"{2 * float(cy[i]):.0f} px? {fix} (gstvla-intrinsics rescales a calibration to them)"
        )


@ProcessorStepRegistry.register(name="gstvla_observation_check")
@dataclass
class GSTVLAObservationCheckStep(ObservationProcessorStep):
    """The policy's input boundary for RGB and state, before anything is resized or normalised.

    - a depth frame packed into an RGB image (``observation.images.<cam>_depth_packed``, how depth crosses
      LeRobot's remote inference: :func:`lerobot_gstvla.depth.pack_depth`) is unpacked to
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
                f"{_rows(~finite.flatten(1).all(1))}; RGB must be finite"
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
            rows = _rows(~finite.all(1))
            raise ValueError(f"{OBS_STATE}: non-finite values in rows {rows}")

    def get_config(self) -> dict[str, Any]:
        return {"cameras": list(self.cameras), "state_dim": self.state_dim}

    def transform_features(self, features):
        return features


@ProcessorStepRegistry.register(name="gstvla_camera_processor")
@dataclass
class GSTVLACameraProcessorStep(ObservationProcessorStep):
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

    def read_unit(self, median: float, key: str, i: int) -> str:
        """The unit ("m" or "mm") in which an image of this raw median depth is a plausible scene."""
        lo, hi = PLAUSIBLE_MEDIAN_DEPTH_M
        lo_m = SPARSE_MIN_MEDIAN_DEPTH_M if self.sparse_depth else lo
        plausible = [
            u for u, f, low in (("m", 1.0, lo_m), ("mm", 1 / MM_PER_M, lo)) if low <= median * f <= hi
        ]
        declared = self.depth_unit
        if declared != "auto" and declared not in plausible:
            other = f"they are {plausible[0]}: " if plausible else ""
            raise ValueError(
                f"{key}: median depth {median:.4g} (image {i}) is implausible in the declared unit "
                f"--policy.depth_unit={declared} ({other}LeRobot datasets read depth in mm unless "
                "--dataset.depth_output_unit=m, robots give raw mm, the simulated envs metres); drop "
                "--policy.depth_unit to read the unit from the values"
            )
        if not plausible:
            if median > hi * MM_PER_M:
                why = (
                    "over 1000 x too far for millimetres: float frames in millimetres, which LeRobot "
                    "stores as metres (info.depth_unit 'm', from the dtype) and multiplies by 1000 on read? "
                    "Set that feature's depth_unit to 'mm' in meta/info.json"
                )
            else:
                why = "depth normalised to [0, 1] (a 16-bit PNG divided by 65535)? Give metric depth"
            raise ValueError(
                f"{key}: median depth {median:.4g} (image {i}) is implausible in metres ({lo:g}-{hi:g}) and "
                f"in millimetres: {why}"
            )
        return declared if declared != "auto" else plausible[0]

    def to_metres(self, depth: torch.Tensor, key: str) -> torch.Tensor:
        """Depth (B, 1, H, W) in metres with invalid pixels 0; an error when an image's depth carries no
        geometry (too few valid pixels) or is in the wrong unit or scale. Depth normalised to [0, 1]
        is caught only when its median differs from the training data's by more than
        DEPTH_SCALE_TOLERANCE: a min-max normalised table scene at about 1 m is indistinguishable from
        metric depth."""
        valid = valid_depth_mask(depth)
        # LeRobot's decoded invalid return is 0.01 in metres and 10 in millimetres: neither votes on the unit
        codes = (depth <= LEROBOT_INVALID_DEPTH_M) | ((depth - INVALID_RETURN_MM).abs() < 0.5)
        vote = valid & ~codes
        if not self.sparse_depth:
            require_valid(
                valid,
                key,
                "(finite and > 0)",
                "it carries no geometry. Check that the depth stream is recorded and read (all zero, NaN or "
                "inf is no depth)",
            )
            require_valid(
                vote,
                key,
                f"once LeRobot's decoded invalid returns (0.01 m, {INVALID_RETURN_MM:g} mm) are removed",
                "the sensor saw nothing in range. Check the depth camera",
            )
        raw = torch.where(vote, depth, float("nan")).flatten(1).nanmedian(dim=1).values
        # an image of a sparse camera with nothing in range is all invalid: no unit to read, none needed
        units = ["m" if math.isnan(m) else self.read_unit(m, key, i) for i, m in enumerate(raw.tolist())]
        to_m = torch.tensor(
            [1.0 if u == "m" else 1 / MM_PER_M for u in units], dtype=depth.dtype, device=depth.device
        ).view(-1, 1, 1, 1)
        if self.depth_scale is not None:  # a sensor counting other units than LeRobot's assumed mm
            to_m = to_m * (self.depth_scale / LEROBOT_RAW_DEPTH_M)
        depth = torch.where(valid, depth * to_m, torch.zeros_like(depth))
        valid = depth > LEROBOT_INVALID_DEPTH_M
        depth = torch.where(valid, depth, torch.zeros_like(depth))
        medians = torch.where(valid, depth, float("nan")).flatten(1).nanmedian(dim=1).values
        ref = None if self.sparse_depth else self.reference_median_m
        for i, median in enumerate(medians.tolist()):
            if ref and not ref / DEPTH_SCALE_TOLERANCE <= median <= ref * DEPTH_SCALE_TOLERANCE:
                raise ValueError(
                    f"{key}: median depth {median:.4g} m (image {i}) is {median / ref:.3g} x the "
                    f"{ref:.4g} m of the data this policy was trained on: depth in another scale or unit? "
                    "A RealSense D405 counts 0.1 mm, which LeRobot reads as mm (10 x too far): give "
                    f"--policy.depth_scale='{{\"{self.camera}\": 0.0001}}', or attach it to the dataset with "
                    "gstvla-intrinsics --depth_scale=0.0001"
                )
        if self.reference_median_m is None and not self.sparse_depth:
            self.reference_median_m = float(medians.median())
            self.trained_depth_unit = units[0]
        return depth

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


@ProcessorStepRegistry.register(name="gstvla_text_processor")
@dataclass
class GSTVLATextProcessorStep(ObservationProcessorStep):
    """Tokenises the instruction (``task``) and, when present, the DA-CoT targets.

    ``observation.dacot`` / ``observation.dacot_valid`` vectors are rendered to the paper-style text
    (invalid and ablated thoughts left out) and tokenised with EOS (a frame with no valid thought gets
    an all-False mask: no CoT supervision); tokens go to
    ``observation.language.*`` and ``observation.dacot.*``. The token budgets, the kept thoughts and the
    text format are those of the policy's ``reasoning`` config, saved with the step.
    """

    tokenizer_json: str = ""
    pad_token: str = "<pad>"
    eos_token: str = "<eos>"
    reasoning: ReasoningConfig = field(default_factory=ReasoningConfig)

    def __post_init__(self):
        if isinstance(self.reasoning, dict):  # as read back from policy_preprocessor.json
            saved = dict(self.reasoning)
            saved["thoughts"] = tuple(saved.get("thoughts", ReasoningConfig.thoughts))
            self.reasoning = ReasoningConfig(**saved)
        if not self.tokenizer_json:
            raise ValueError(
                "GSTVLATextProcessorStep needs tokenizer_json (build it with make_gstvla_pre_post_processors)"
            )
        self.tokenizer = PreTrainedTokenizerFast(
            tokenizer_object=Tokenizer.from_str(self.tokenizer_json),
            pad_token=self.pad_token,
            eos_token=self.eos_token,
        )

    @classmethod
    def from_tokenizer(cls, tokenizer, **kw) -> GSTVLATextProcessorStep:
        if not isinstance(tokenizer, PreTrainedTokenizerFast):
            raise TypeError(
                f"{type(tokenizer).__name__} is not a fast tokenizer; GST-VLA stores tokenizer.json"
            )
        return cls(
            tokenizer_json=tokenizer.backend_tokenizer.to_str(),
            pad_token=tokenizer.pad_token,
            eos_token=tokenizer.eos_token,
            **kw,
        )

    def observation(self, obs: dict[str, Any]) -> dict[str, Any]:
        comp = self.transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        task = comp.get("task")
        if task is None:
            raise KeyError(
                "the instruction 'task' is missing from the batch (a LeRobotDataset gives it per frame)"
            )
        batch = self._batch_size(obs)
        if isinstance(task, str):
            texts = [task]
        elif isinstance(task, (list, tuple)):
            texts = list(task)
        else:
            raise TypeError(
                f"'task' is {type(task).__name__} {task!r}; GST-VLA needs the instruction as a string, or a "
                "list of one string per frame"
            )
        if (
            len(texts) == 1
        ):  # one instruction for the whole batch (LeRobot's to_batch wraps a string in a list)
            texts = texts * batch
        if len(texts) != batch:
            raise ValueError(
                f"'task' has {len(texts)} instructions for a batch of {batch}: give one per frame, "
                f"or one string for all"
            )
        no_robot = comp.get(FRAME_ACTION_IS_PAD)  # depth-only scene frames have no instruction
        no_robot = [False] * batch if no_robot is None else no_robot.reshape(-1).tolist()
        empty = [
            i
            for i, t in enumerate(texts)
            if (not isinstance(t, str) or not t.strip()) and not (no_robot[i] and t == "")
        ]
        if empty:
            raise ValueError(
                f"'task' is empty (or not a string) for frames {empty}; GST-VLA needs an instruction"
            )
        ids, mask = encode_instructions(self.tokenizer, texts, self.reasoning.max_instruction_tokens)
        obs[OBS_LANGUAGE_TOKENS], obs[OBS_LANGUAGE_ATTENTION_MASK] = ids, mask
        if self.reasoning.use_cot and OBS_DACOT in obs:
            if OBS_DACOT_VALID not in obs:
                raise KeyError(f"{OBS_DACOT} is present without {OBS_DACOT_VALID}")
            vec = np.atleast_2d(
                obs[OBS_DACOT].detach().cpu().float().numpy()
            )  # (B, D); a single frame is B = 1
            valid = np.atleast_2d(obs[OBS_DACOT_VALID].detach().cpu().bool().numpy())
            bad = ~(np.isfinite(vec) & (np.abs(vec) <= DACOT_MAX_ABS)) & valid
            if bad.any():
                rows = sorted(set(np.nonzero(bad)[0].tolist()))
                raise ValueError(
                    f"{OBS_DACOT}: valid entries that are non-finite or beyond +-{DACOT_MAX_ABS} "
                    f"(metres, unit vectors) in rows {rows} of the batch (e.g. {vec[bad][:3].tolist()}): "
                    f"a corrupt annotation; re-run gstvla-annotate or mark them invalid"
                )
            obs[OBS_DACOT_TOKENS], obs[OBS_DACOT_MASK] = encode_dacot(
                self.tokenizer, vec, valid, self.reasoning
            )
        return obs

    @staticmethod
    def _batch_size(obs: dict[str, Any]) -> int:
        for value in obs.values():
            if isinstance(value, torch.Tensor) and value.ndim >= 1:
                return value.shape[0]
        return 1

    def get_config(self) -> dict[str, Any]:
        return {
            "tokenizer_json": self.tokenizer_json,
            "pad_token": self.pad_token,
            "eos_token": self.eos_token,
            "reasoning": json.loads(json.dumps(asdict(self.reasoning))),
        }

    def transform_features(self, features):
        obs = features[PipelineFeatureType.OBSERVATION]
        obs[OBS_LANGUAGE_TOKENS] = PolicyFeature(
            FeatureType.LANGUAGE, (self.reasoning.max_instruction_tokens,)
        )
        obs[OBS_LANGUAGE_ATTENTION_MASK] = PolicyFeature(
            FeatureType.LANGUAGE, (self.reasoning.max_instruction_tokens,)
        )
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


def make_gstvla_pre_post_processors(
    config: GSTVLAConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    dataset_meta=None,
    tokenizer=None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    steps = make_default_policy_processor_steps(config, dataset_stats)
    steps.normalize.normalize_observation_keys = set(NORMALIZED_OBSERVATION_KEYS)
    check_step = GSTVLAObservationCheckStep(
        cameras=config.camera_names,
        state_dim=config.input_features[OBS_STATE].shape[0] if OBS_STATE in config.input_features else None,
    )
    text_step = GSTVLATextProcessorStep.from_tokenizer(
        tokenizer if tokenizer is not None else build_tokenizer(config.reasoning), reasoning=config.reasoning
    )
    input_steps = [
        steps.rename_observations,
        steps.add_batch_dim,
        check_step,
        *camera_steps(config),
        text_step,
        steps.to_device,
        steps.normalize,
    ]
    output_steps = [steps.unnormalize, steps.to_cpu]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)


def check_processor_file(path: Path) -> None:
    """A saved pipeline may name only registered steps of LeRobot or of this package.

    LeRobot builds each step of a ``policy_*processor.json`` from its ``registry_name`` or, failing
    that, by importing the ``class`` path it names, before any type check; a checkpoint from an
    unreviewed source could so run code of its author's choosing (LeRobot issue #4219). Every GST-VLA
    step is registered, so a GST-VLA checkpoint never needs an import path: one that has one, or names
    a step nobody registered, is refused before anything is constructed.
    """
    try:
        entries = json.loads(path.read_text())["steps"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(
            f"{path}: not a readable processor pipeline file ({err}); re-save the checkpoint"
        ) from err
    for i, entry in enumerate(entries):
        name = entry.get("registry_name") if isinstance(entry, dict) else None
        if name is None:
            raise ValueError(
                f"{path}: step {i} names no registered step (import path {entry.get('class')!r} "
                f"if any); GST-VLA checkpoints contain registered steps only: refusing to import it"
            )
        try:
            cls = ProcessorStepRegistry.get(name)
        except KeyError as err:
            raise ValueError(f"{path}: step {i} {name!r} is not a registered processor step") from err
        if not cls.__module__.startswith(("lerobot.", "lerobot_gstvla.")):
            raise ValueError(
                f"{path}: step {i} {name!r} is registered by {cls.__module__}, neither LeRobot nor "
                f"GST-VLA; refusing it"
            )
        legacy = (
            sorted(set(entry.get("config", {})) & set(LEGACY_TEXT_FIELDS))
            if name == "gstvla_text_processor"
            else []
        )
        if legacy:
            raise ValueError(
                f"{path}: step {i} {name!r} holds {legacy}, the text settings of GST-VLA checkpoints saved "
                f"before the step stored the policy's reasoning config; replace them by "
                f'"reasoning": <the "reasoning" section of config.json> (its max_cot_tokens and '
                f"thoughts are what the step used), or save the processors again"
            )


def make_gstvla_pre_post_processors_from_pretrained(
    config: GSTVLAConfig,
    pretrained_path: str | Path,
    *,
    revision: str | None = None,
    preprocessor_overrides: dict[str, Any] | None = None,
    postprocessor_overrides: dict[str, Any] | None = None,
    preprocessor_config_filename: str = "policy_preprocessor.json",
    postprocessor_config_filename: str = "policy_postprocessor.json",
    **_,
):
    """LeRobot's hook for loading this policy's saved processors (``make_pre_post_processors`` with a
    pretrained path, as ``lerobot-eval`` and ``lerobot-train --policy.path`` call it): each pipeline file
    is checked by :func:`check_processor_file` first, then loaded with remote code refused."""
    from lerobot.processor import load_pretrained_policy_processors

    for filename in (preprocessor_config_filename, postprocessor_config_filename):
        local = Path(pretrained_path) / filename
        if not local.is_file():
            from huggingface_hub import hf_hub_download

            try:
                local = Path(hf_hub_download(str(pretrained_path), filename, revision=revision))
            except Exception as err:  # noqa: BLE001  (offline, missing repo or file: name it)
                raise FileNotFoundError(
                    f"{filename} of {pretrained_path}: not a local file and not downloadable "
                    f"({type(err).__name__}: {err})"
                ) from err
        check_processor_file(local)
    pre, post = load_pretrained_policy_processors(
        pretrained_path,
        revision=revision,
        preprocessor_overrides=preprocessor_overrides,
        postprocessor_overrides=postprocessor_overrides,
        preprocessor_config_filename=preprocessor_config_filename,
        postprocessor_config_filename=postprocessor_config_filename,
        trust_remote_code=False,
    )
    check_normaliser_stats(config, pre, post, pretrained_path)
    return pre, post


def check_normaliser_stats(config: GSTVLAConfig, pre, post, where) -> None:
    """The saved state and action statistics fit the policy's features and are finite (else the first
    inference would fail inside the normaliser, or act on NaN)."""
    from lerobot.processor import NormalizerProcessorStep, UnnormalizerProcessorStep

    features = {**config.input_features, **config.output_features}
    for pipeline in (pre, post):
        for i, step in enumerate(pipeline.steps):
            if not isinstance(step, (NormalizerProcessorStep, UnnormalizerProcessorStep)):
                continue
            file = f"{pipeline.name}_step_{i}_{step.__class__.__name__}"
            for fname in (
                Path(where).glob(f"{pipeline.name}_step_{i}_*.safetensors") if Path(where).is_dir() else []
            ):
                file = fname.name
            for key, stats in (step.stats or {}).items():
                if key not in features or key not in (*NORMALIZED_OBSERVATION_KEYS, "action"):
                    continue  # only state and action are normalised
                shape = tuple(features[key].shape)
                for name, value in stats.items():
                    value = torch.as_tensor(value)
                    if name == "count":
                        continue
                    if tuple(value.shape) != shape:
                        raise ValueError(
                            f"{file}: {key} statistic {name!r} has shape {tuple(value.shape)}, the "
                            f"policy's is {shape}: statistics of another dataset; re-save the checkpoint"
                        )
                    if not torch.isfinite(value).all():
                        raise ValueError(
                            f"{file}: {key} statistic {name!r} is not finite; recompute the dataset stats"
                        )
