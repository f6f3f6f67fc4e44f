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
