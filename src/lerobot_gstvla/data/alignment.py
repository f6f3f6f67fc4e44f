"""Is the depth aligned to the colour image? An edge-agreement test over a few recorded frames.

GST-VLA lifts the RGB pixel (u, v) with the depth at the same pixel (u, v), so the depth must be
registered to the colour image. LeRobot 0.7.1 records a RealSense's depth as
``observation.images.<cam>_depth`` without ever calling ``rs.align``: on a D435 / D455 the depth stays in
the depth imager's geometry (a wider field of view and a ~15 mm baseline to the colour sensor), so the
object outlines in the depth are scaled and displaced against the outlines in the colour image.

Method. Where depth jumps (an object's silhouette against what is behind it) the colour image nearly
always has an edge too: two surfaces meet there, under different light and usually of different paint.
So, in several (rgb, depth) frames:

- :func:`depth_edges`: pixels whose depth differs from a valid 4-neighbour by more than
  ``DEPTH_JUMP_REL`` (3 %) of the nearer of the two depths; both sides of the jump are marked, an
  invalid pixel (depth 0) is never an edge nor a neighbour. The depth is first 3 x 3 median-filtered
  where the window is all valid (a step stays where it is, pixel noise drops ~2.4 x) and edges in
  8-connected runs under ``MIN_EDGE_RUN`` (10) pixels are dropped (speckle, flying pixels; a silhouette
  is a long curve). 3 % is well above a RealSense's pixel-to-pixel depth noise at table-top range
  (~0.2-0.4 % at 0.5-1 m) and above the change between adjacent rows of a table seen at a slant, yet a
  box 2 cm proud of a table 60 cm away (3.3 %) is an edge. Measured: 1 % and 2 % depth noise still give
  "aligned" (score 1.0 and 0.99 at (0, 0)); without the median and the run filter 1 % noise alone put
  the aligned score at 0.30.
- :func:`colour_edges`: the largest Sobel magnitude over the colour channels (0-255; a red box on a
  grey table of equal luminance has no grey edge) above ``COLOUR_EDGE_FRACTION``
  (1/4) of the frame's ``COLOUR_EDGE_PERCENTILE`` (99.5th) percentile magnitude and at least
  ``COLOUR_EDGE_MIN`` (48: a step of 12 levels, Sobel gives 4 x the step), dilated by 1 px. Relative
  to the frame's strong edges, so that it follows the exposure and the contrast of the scene and counts
  an outline of a quarter of the strongest contrast; a high percentile rather than the maximum, so that
  a few saturated specks do not set it; an absolute floor so that sensor noise (std 3 per channel gives
  Sobel components of std ~10; the largest of the three channels' magnitudes exceeds 48 at 8e-5 of the
  pixels, 40 at 2e-3, measured on 256 x 256 noise) is not taken for edges in a frame without contrast.
- :func:`edge_agreement`: for every integer shift (dy, dx) in [-max_shift, max_shift]^2, the share of
  depth-edge pixels (i, j) whose shifted position (i + dy, j + dx) is a colour edge, summed over the
  frames (pixels shifted off the image are not counted). Convention: the best shift carries the depth
  onto the colour image, ``np.roll(depth, best_shift, axis=(0, 1))`` lines them up; depth whose content
  sits (3, -5) px (down 3, left 5) from the colour gives (-3, 5). A depth edge (2 px wide) fits a colour
  edge (4 px wide) at 3 x 3 shifts: the best shift is the centre of that plateau (the shifts within
  ``PLATEAU_TOL`` of the maximum, connected to it).

Verdict (:class:`AlignmentReport`). Measured on the frames of ``tests/test_alignment.py`` (a slanted
table and three boxes of distinct colours, 96 x 128 px, 3 frames, grey noise of std 3, depth noise
0.3 %) and on a harder variant of them (RGB blurred with sigma 1 px, foreground fattened by 1 px in
the depth, an invalid shadow 3 px wide beside each box, depth noise 1 %); scores at (0, 0) / best /
median over the shifts:

  aligned                    1.00 / 1.00 at (0, 0) / 0.23     harder: 0.99 / 0.99 / 0.31
  depth moved (3, -5) px     0.08 / 1.00 at (-3, 5) / 0.21    harder: 0.33 / 0.99 at (-3, 4) / 0.31
  moved (3, 0) px            0.54 / 1.00 at (-3, 0) / 0.23    harder: 0.65 / 0.99 / 0.31
  moved (2, 0) px            0.78 / 1.00 at (-2, 0) / 0.23    ("aligned": under the resolution)
  depth 1.25 x wider field   0.32 / 0.39 / 0.25               harder: 0.31 / 0.45 / 0.30
  (scene 0.8 x as large, the test's "rescaled by 1.25")
  depth 1.38 x wider (D435)  0.24 / 0.38 / 0.23               harder: 0.27 / 0.42 / 0.26
  depth 1.25 x narrower      0.25 / 0.36 / 0.21               harder: 0.19 / 0.34 / 0.23
  depth 1.38 x narrower      0.21 / 0.28 / 0.15               harder: 0.17 / 0.29 / 0.16
  depth 1.1 x wider          0.47 / 0.51 / 0.26               harder: 0.77 / 0.76 / 0.28 ("aligned")
  depth moved (12, 0) px     0.38 / 0.53 at (-8, 0) / 0.09    harder: 0.32 / 0.51 at (-8, -1) / 0.14
  boxes of the table colour  0.00 / 0.00 / 0.00; random noise images 1.00 / 1.00 / 1.00; table alone:
                             no depth edges

- ``"undetermined"``: fewer than ``MIN_DEPTH_EDGES`` (200) depth-edge pixels in all (no depth
  discontinuities: a table alone has none; 200 is about two box outlines at 64 x 48); or a flat map: the
  best score under ``SCORE_FLOOR`` (0.4) or under ``CONTRAST`` (2) x the median over the shifts (rescaled
  depth: best / median 1.5-1.9, best 0.28-0.45; aligned or shifted: best / median >= 3.2, best >= 0.98;
  no colour contrast at the depth edges: 0; colour texture everywhere: best / median 1.0).
- ``"misaligned"``: the best shift is at least ``MIN_OFFSET_PX`` (2) px from (0, 0) (Chebyshev) and
  scores at least ``MISALIGNED_RATIO`` (1.5) x the score at (0, 0) (shifted: 1.5-12.5, the least a
  3 px shift along one axis in the harder frames; aligned: the best shift is (0, 0), ratio 1).
- ``"aligned"``: the score at (0, 0) is at least ``ALIGNED_FLOOR`` (0.6) and ``CONTRAST`` x the median
  (aligned: 0.99-1.0; a 1.25-1.38 x scale: 0.17-0.32; a shift of 12 px, beyond the search: 0.38,
  "undetermined", and in the harder frames "misaligned" at the rim of the search).
- otherwise ``"undetermined"`` (a weak peak).

What it can and cannot catch. It measures a pure image shift and nothing else. Unaligned RealSense
depth is a scale (the depth imager's field of view: a D435's depth is ~87 deg wide, its colour ~69 deg,
so the depth shows the scene ~0.72 x as large about its principal point) plus a parallax shift of
f x 15 mm / z (18 px at 0.5 m and 640 px wide, more than the default search of 8 px). A scale moves
each outline by (1 - scale) x its distance from the centre, each object in another direction: that
shows up as a best shift away from zero when one object dominates the depth edges ("misaligned",
caught), or as a low, flat score map when the objects disagree, which is what the measured rescaled
frames give: "undetermined", a warning that names this cause, not a refusal. So a real unaligned
D435 recording will usually come out "undetermined", not "misaligned"; it is never called "aligned"
unless its scale error is small (at 128 px wide a 5 % scale scores 0.82 at (0, 0), and a 10 % one in
the blurred harder frames 0.77: both "aligned").
It cannot tell a low score from misalignment from a low score from depth edges without colour contrast
(objects of the table's colour, a dark scene), nor resolve an offset under ~3 px (2 px scores 0.78 at
(0, 0): "aligned", within what the 4 px wide colour edges blur). It would call aligned depth
"misaligned" only if the scene's colour edges were themselves offset from its depth edges everywhere
(a painted border beside every real one).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

DEPTH_JUMP_REL = 0.03  # a depth edge: a jump to a valid 4-neighbour above 3 % of the nearer depth ...
MIN_EDGE_RUN = 10  # ... in an 8-connected run of at least 10 edge pixels (isolated jumps are noise)
COLOUR_EDGE_FRACTION = 0.25  # a colour edge: Sobel magnitude above 1/4 of the frame's strong edges ...
COLOUR_EDGE_PERCENTILE = 99.5  # ... its 99.5th percentile magnitude ...
COLOUR_EDGE_MIN = 48.0  # ... and at least 48 (a step of 12 levels; Sobel gives 4 x the step)
MIN_DEPTH_EDGES = 200  # fewer depth-edge pixels over all frames: "undetermined"
SCORE_FLOOR = 0.4  # the best score must reach this share of depth edges on colour edges
CONTRAST = 2.0  # ... and this multiple of the median score over all shifts (else a flat map)
ALIGNED_FLOOR = 0.6  # "aligned": the score at (0, 0) must reach this (and CONTRAST x the median)
PLATEAU_TOL = 0.02  # shifts within this of the best score form its plateau (the best shift: its centre)
MISALIGNED_RATIO = 1.5  # "misaligned": the best score >= 1.5 x the score at (0, 0) ...
MIN_OFFSET_PX = 2  # ... at a shift at least 2 px (Chebyshev) from (0, 0)


@dataclass(frozen=True)
class AlignmentReport:
    """The result of :func:`edge_agreement`.

    ``scores[dy + max_shift, dx + max_shift]`` is the share of depth-edge pixels on a colour edge at
    shift (dy, dx); ``best_shift`` carries the depth onto the colour image (see the module docstring).
    """

    verdict: str  # "aligned" | "misaligned" | "undetermined"
    score_at_zero: float
    best_shift: tuple[int, int]  # (dy, dx) pixels
    best_score: float
    median_score: float  # the median over all shifts: the background of the score map
    n_depth_edges: int  # depth-edge pixels over all frames
    reason: str  # one sentence: why this verdict
    scores: np.ndarray  # (2 max_shift + 1, 2 max_shift + 1) float64

    def summary(self) -> str:
        """One line: the verdict and the scores."""
        dy, dx = self.best_shift
        return (
            f"{self.verdict}: score {self.score_at_zero:.2f} at (0, 0), best {self.best_score:.2f} at "
            f"(dy, dx) = ({dy}, {dx}), median {self.median_score:.2f}, {self.n_depth_edges} depth-edge "
            f"pixels ({self.reason})"
        )


def depth_edges(depth_m: np.ndarray, rel: float = DEPTH_JUMP_REL, min_run: int = MIN_EDGE_RUN) -> np.ndarray:
    """bool (H, W): pixels whose depth differs from a valid 4-neighbour by more than ``rel`` x the
    nearer of the two depths (both sides of the jump), after a 3 x 3 median where the window is all
    valid, in 8-connected runs of at least ``min_run`` pixels (1: keep all). Depth in metres (any unit
    works: the test is relative), (H, W) or (H, W, 1); 0, negative or non-finite = invalid, never an
    edge and never a neighbour."""
    d = np.asarray(depth_m, dtype=np.float64)
    if d.ndim == 3 and d.shape[-1] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W) (or (H, W, 1)), got shape {d.shape}")
    valid = np.isfinite(d) & (d > 0)
    d = np.where(valid, d, 0.0).astype(np.float32)
    # a 3 x 3 median where all 9 pixels are valid: it keeps a step where it is and cuts pixel noise
    # by ~2.4 x (a zero in the window would pull the median down, so pixels next to a hole stay raw)
    full = cv2.erode(valid.astype(np.uint8), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
    d = np.where(full.astype(bool), cv2.medianBlur(d, 3), d)
    edges = np.zeros(d.shape, dtype=bool)
    for axis in (0, 1):
        a = d[:-1] if axis == 0 else d[:, :-1]
        b = d[1:] if axis == 0 else d[:, 1:]
        va = valid[:-1] if axis == 0 else valid[:, :-1]
        vb = valid[1:] if axis == 0 else valid[:, 1:]
        jump = va & vb & (np.abs(a - b) > rel * np.minimum(a, b))
        if axis == 0:
            edges[:-1] |= jump
            edges[1:] |= jump
        else:
            edges[:, :-1] |= jump
            edges[:, 1:] |= jump
    if min_run > 1:  # drop isolated jumps (speckle noise, flying pixels): a silhouette is a long curve
        _, labels, stats, _ = cv2.connectedComponentsWithStats(edges.astype(np.uint8), connectivity=8)
        keep = stats[:, cv2.CC_STAT_AREA] >= min_run
        keep[0] = False  # the background label
        edges = keep[labels]
    return edges


def _channels(rgb: np.ndarray) -> np.ndarray:
    """float32 (H, W, 3) in [0, 255] of an RGB image: uint8 (H, W, 3), or float in [0, 1]."""
    img = np.asarray(rgb)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"rgb must be (H, W, 3), got shape {img.shape}")
    return img.astype(np.float32) if img.dtype == np.uint8 else np.asarray(img, np.float32) * 255.0


def colour_edges(rgb: np.ndarray) -> np.ndarray:
    """bool (H, W): the largest Sobel magnitude over the three colour channels above
    max(COLOUR_EDGE_MIN, COLOUR_EDGE_FRACTION x its COLOUR_EDGE_PERCENTILE-th percentile), dilated by 1 px
    (a 3 x 3 square). Per channel, not of the grey image: a red box on a grey table of the same
    luminance has edges in R and B and none in grey. ``rgb``: uint8 (H, W, 3) or float (H, W, 3) in
    [0, 1]. Why this threshold: the module docstring."""
    img = _channels(rgb)
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE)  # (H, W, 3)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE)
    mag = np.hypot(gx, gy).max(axis=-1)  # (H, W)
    threshold = max(COLOUR_EDGE_MIN, COLOUR_EDGE_FRACTION * float(np.percentile(mag, COLOUR_EDGE_PERCENTILE)))
    edges = (mag > threshold).astype(np.uint8)
    return cv2.dilate(edges, np.ones((3, 3), np.uint8)).astype(bool)


def _best_shift(scores: np.ndarray, max_shift: int) -> tuple[int, int]:
    """The centre of the plateau around the maximum: a depth edge 2 px wide fits a colour edge 4 px
    wide at 3 x 3 shifts that all score the maximum; the centre of those (the shifts within
    PLATEAU_TOL of the maximum, 8-connected to the argmax) is the offset of the edges."""
    near = (scores >= scores.max() - PLATEAU_TOL).astype(np.uint8)
    _, labels = cv2.connectedComponents(near, connectivity=8)
    peak = np.unravel_index(int(np.argmax(scores)), scores.shape)
    ys, xs = np.nonzero(labels == labels[peak])
    return int(np.rint(ys.mean())) - max_shift, int(np.rint(xs.mean())) - max_shift


def _verdict(scores: np.ndarray, n_edges: int, max_shift: int) -> tuple[str, tuple[int, int], str]:
    """(verdict, best shift, reason) of a score map; the rules: the module docstring."""
    zero = float(scores[max_shift, max_shift])
    median = float(np.median(scores))
    best = _best_shift(scores, max_shift)
    best_value = float(scores[best[0] + max_shift, best[1] + max_shift])
    if n_edges < MIN_DEPTH_EDGES:
        return "undetermined", best, f"under {MIN_DEPTH_EDGES} depth-edge pixels: no depth discontinuities"
    if best_value < SCORE_FLOOR or best_value < CONTRAST * median:
        reason = (
            f"no shift puts the depth edges on colour edges (best under {SCORE_FLOOR:g} or under "
            f"{CONTRAST:g} x the median): depth not aligned by a scale (another field of view) or a shift "
            f"beyond {max_shift} px, or depth edges without colour contrast, or colour texture everywhere"
        )
        return "undetermined", best, reason
    if max(abs(best[0]), abs(best[1])) >= MIN_OFFSET_PX and best_value >= MISALIGNED_RATIO * zero:
        return "misaligned", best, f"the depth edges lie on the colour edges {best} px away, not at (0, 0)"
    if zero >= ALIGNED_FLOOR and zero >= CONTRAST * median:
        return "aligned", best, "the depth edges lie on the colour edges at (0, 0)"
    reason = (
        f"a weak peak: {zero:.2f} at (0, 0) is under {ALIGNED_FLOOR:g} (a scale, or a shift beyond "
        f"{max_shift} px, would do this)"
    )
    return "undetermined", best, reason


def edge_agreement(frames: Iterable[tuple[np.ndarray, np.ndarray]], max_shift: int = 8) -> AlignmentReport:
    """Edge agreement of depth and colour over ``frames`` of (rgb uint8 (H, W, 3) or float in [0, 1],
    depth metres (H, W); 0 = invalid), for every shift in [-max_shift, max_shift]^2; the verdict and its
    thresholds: the module docstring."""
    if max_shift < MIN_OFFSET_PX:
        raise ValueError(f"max_shift={max_shift} must be at least {MIN_OFFSET_PX} px")
    m = int(max_shift)
    n = 2 * m + 1
    hits = np.zeros((n, n), dtype=np.int64)
    counted = np.zeros((n, n), dtype=np.int64)
    n_edges = 0
    for rgb, depth in frames:
        de = depth_edges(depth)
        ce = colour_edges(rgb)
        if de.shape != ce.shape:
            raise ValueError(f"depth {de.shape} and rgb {ce.shape} must have the same H x W")
        H, W = ce.shape
        ii, jj = np.nonzero(de)
        n_edges += ii.size
        padded = np.pad(ce, m, constant_values=False)
        inside = np.pad(np.ones((H, W), dtype=bool), m, constant_values=False)
        for a, dy in enumerate(range(-m, m + 1)):
            rows = ii + m + dy
            for b, dx in enumerate(range(-m, m + 1)):
                cols = jj + m + dx
                hits[a, b] += int(np.count_nonzero(padded[rows, cols]))
                counted[a, b] += int(np.count_nonzero(inside[rows, cols]))
    scores = np.divide(hits, counted, out=np.zeros((n, n)), where=counted > 0)
    verdict, best, reason = _verdict(scores, n_edges, m)
    return AlignmentReport(
        verdict=verdict,
        score_at_zero=float(scores[m, m]),
        best_shift=best,
        best_score=float(scores[best[0] + m, best[1] + m]),
        median_score=float(np.median(scores)),
        n_depth_edges=n_edges,
        reason=reason,
        scores=scores,
    )
