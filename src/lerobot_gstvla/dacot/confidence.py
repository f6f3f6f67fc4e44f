"""A run-time confidence of a generated DA-CoT, computed without ground truth (docs/method.md §8).

The paper proposes the c1 error as a confidence signal (above 5 cm, success falls below 30 %) but the
error needs the true centroid. What the policy does have at run time is the observed depth: a correct
c1 lies on or just behind the visible surface where it projects. The score is

    r = | z_c1 - D(u, v) |,    (u, v) = projection of c1 with K,    confidence = exp(-r / 5 cm)

with D(u, v) the median valid depth in a 5 x 5 pixel window around the projection. A c1 that is missing,
behind the camera, outside the image or over invalid depth scores 0 (and r is NaN). A centroid sits
behind the surface by about the object's half-depth (2.5 cm for the Fetch cubes, 1 cm for the reach
target), so a perfect c1 scores about 0.6-0.8, not 1. The score checks depth consistency only: a c1 on
the wrong object's surface scores high; its use is measured by ``python -m lerobot_gstvla.experiments.cot_success``.
"""

from __future__ import annotations

import math

import numpy as np

SCALE_M = 0.05
WINDOW = 2  # pixels on each side of the projection


def depth_agreement(
    centroid: tuple[float, ...] | None, depth: np.ndarray, K: np.ndarray
) -> tuple[float, float]:
    """(confidence in [0, 1], residual r in metres or NaN) of a camera-frame c1 against a z-depth map
    (H, W) in metres (0 / non-finite = invalid) seen with K (3, 3)."""
    if centroid is None:
        return 0.0, math.nan
    x, y, z = (float(c) for c in centroid[:3])
    if not z > 0:
        return 0.0, math.nan
    H, W = depth.shape
    u, v = K[0, 0] * x / z + K[0, 2], K[1, 1] * y / z + K[1, 2]  # continuous pixel coordinates
    if not (0 <= u < W and 0 <= v < H):
        return 0.0, math.nan
    j, i = int(u), int(v)  # the pixel whose square contains (u, v)
    patch = depth[max(i - WINDOW, 0) : i + WINDOW + 1, max(j - WINDOW, 0) : j + WINDOW + 1]
    valid = patch[np.isfinite(patch) & (patch > 0)]
    if not valid.size:
        return 0.0, math.nan
    r = abs(z - float(np.median(valid)))
    return math.exp(-r / SCALE_M), r
