"""LeRobot's depth conventions, in one place: units, the codec's invalid return, what a depth camera writes.

LeRobot 0.7.1 records a depth camera (a RealSense with ``use_depth: true``) as
``observation.images.<cam>_depth``: raw uint16 frames that it takes for millimetres (integer dtype ->
``info.depth_unit = "mm"``; float frames are taken for metres), stored by default as a 12-bit log-quantised
HEVC video over 0.01-10 m, and decoded to ``--dataset.depth_output_unit`` (default ``"mm"``). The codec
maps an invalid return (0) to its lowest code, which decodes as 0.01 m: :func:`metric_depth` turns that back
into 0. GST-VLA's recorder writes simulated depth the same way (:func:`depth_as_recorded`), so the demo and
the tests read depth exactly as a user's dataset gives it.
"""

from __future__ import annotations

import numpy as np
import torch

MM_PER_M = 1000.0
# The codec's lowest code decodes as DEFAULT_DEPTH_MIN = 0.01 m (lerobot.configs.video) and the next as
# 0.0111 m: depth at or below this is a sensor's invalid return, like a zero.
LEROBOT_INVALID_DEPTH_M = 0.0105
# The same return decoded in millimetres (LeRobot's default output unit): exactly 10.
INVALID_RETURN_MM = 10.0
# The largest depth a uint16 millimetre frame holds; beyond it a sensor reports no return.
UINT16_MAX_M = 65.535


def depth_as_recorded(depth_m: np.ndarray) -> np.ndarray:
    """Metric depth (metres; 0, negative or non-finite = invalid) -> the frame a RealSense hands LeRobot's
    recorder: uint16 millimetres with 0 = invalid, same shape."""
    d = np.asarray(depth_m, dtype=np.float64)
    valid = np.isfinite(d) & (d > LEROBOT_INVALID_DEPTH_M) & (d < UINT16_MAX_M)
    return np.where(valid, np.round(d * MM_PER_M), 0).astype(np.uint16)


def metric_depth(depth_m: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    """Depth read from a LeRobot dataset in metres (``depth_output_unit="m"``) with the codec's invalid
    return (<= LEROBOT_INVALID_DEPTH_M), zeros, negative and non-finite values set to 0 = invalid."""
    if isinstance(depth_m, torch.Tensor):
        valid = torch.isfinite(depth_m) & (depth_m > LEROBOT_INVALID_DEPTH_M)
        return torch.where(valid, depth_m, torch.zeros_like(depth_m))
    d = np.asarray(depth_m)
    return np.where(np.isfinite(d) & (d > LEROBOT_INVALID_DEPTH_M), d, 0).astype(d.dtype, copy=False)


# ---- depth in the bytes of an RGB image (remote inference) --------------------------------------------
# LeRobot 0.7.1's remote rollout declares every camera feature of the robot as HWC uint8 RGB, so a depth
# camera travels to a policy server only as three uint8 channels: the millimetres' high byte, their low
# byte, and a check byte that only the exact pair gives. The server's policy runner hands the image over
# as k / 255 floats, and round(x * 255) gives every k back exactly; a lossy encoding (JPEG) changes the
# bytes, which the check byte shows on nearly every pixel.
PACKED_CHECK_KEY = 0xA5


def pack_depth(depth: np.ndarray) -> np.ndarray:
    """A depth frame (H, W) or (H, W, 1), uint16 millimetres as LeRobot's RealSense gives it, or float
    metres (0, negative and non-finite = no return) -> (H, W, 3) uint8: high byte, low byte,
    high ^ low ^ PACKED_CHECK_KEY. A float frame is rounded to whole millimetres (:func:`depth_as_recorded`)."""
    d = np.asarray(depth)
    if d.ndim == 3 and d.shape[-1] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise ValueError(f"a depth frame is (H, W) or (H, W, 1); got shape {d.shape}")
    if d.dtype.kind == "f":
        d = depth_as_recorded(d)
    elif d.dtype != np.uint16:
        raise TypeError(f"depth frame of dtype {d.dtype}: give uint16 millimetres or float metres")
    hi, lo = (d >> 8).astype(np.uint8), (d & 0xFF).astype(np.uint8)
    return np.stack([hi, lo, hi ^ lo ^ np.uint8(PACKED_CHECK_KEY)], axis=-1)


def unpack_depth(packed: torch.Tensor, key: str) -> torch.Tensor:
    """(B, 3, H, W) packed depth, uint8 or as k / 255 floats (LeRobot's policy runner divides every RGB
    feature by 255) -> (B, 1, H, W) float32 millimetres. A pixel whose check byte disagrees is an error
    naming ``key``: the bytes were changed on the way (a lossy image encoding)."""
    if packed.ndim != 4 or packed.shape[1] != 3:
        raise ValueError(f"{key}: packed depth is (B, 3, H, W); got shape {tuple(packed.shape)}")
    if packed.dtype == torch.uint8:
        k = packed.to(torch.int32)
    elif packed.is_floating_point():
        scaled = packed.double() * 255.0
        k = scaled.round()
        if (
            not torch.isfinite(scaled).all()
            or (scaled - k).abs().max() > 1e-3
            or k.min() < 0
            or k.max() > 255
        ):
            raise ValueError(f"{key}: packed depth values are not k / 255 for bytes k")
        k = k.to(torch.int32)
    else:
        raise TypeError(f"{key}: packed depth of dtype {packed.dtype}; expected uint8 or k / 255 floats")
    hi, lo, check = k[:, 0], k[:, 1], k[:, 2]
    bad = (hi ^ lo ^ PACKED_CHECK_KEY) != check
    if bad.any():
        raise ValueError(
            f"{key}: {int(bad.sum())} of {bad.numel()} pixels fail the packed-depth check byte: the depth was "
            "changed on the way. A lossy image encoding does that: run the robot with --inference.encoding=raw "
            "(not jpeg)"
        )
    return (hi * 256 + lo).unsqueeze(1).to(torch.float32)
