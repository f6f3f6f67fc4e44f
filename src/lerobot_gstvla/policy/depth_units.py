"""Depth as the camera step reads it: metres or millimetres told apart by the values, a sensor's own scale,
LeRobot's decoded invalid return, and the checks that depth carries geometry at the scale the policy was
trained on.
"""

from __future__ import annotations

import math

import torch

from lerobot_gstvla.data.depth import INVALID_RETURN_MM, LEROBOT_INVALID_DEPTH_M, MM_PER_M
from lerobot_gstvla.model.geometry import valid_depth_mask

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


class DepthUnitsMixin:
    """``read_unit`` and ``to_metres`` of :class:`~lerobot_gstvla.policy.camera_processor.GSTVLACameraProcessorStep`,
    which holds the settings they read: ``camera``, ``depth_unit``, ``sparse_depth``, ``depth_scale``, and
    the ``reference_median_m`` / ``trained_depth_unit`` they set on the first good batch."""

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
