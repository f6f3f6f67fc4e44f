"""Object localisation for DA-CoT annotation (docs/method.md §5): which pixels are the task object.

A locator turns one frame and a phrase of the instruction ("red cube") into a boolean pixel mask, from
which :mod:`lerobot_gstvla.data.annotation.annotator` back-projects the object's points with the depth map and K.

- :class:`SegmentationLocator`: the simulator's instance segmentation stored by ``gstvla-record``
  (``sim.segmentation.<cam>``, id i + 1 for object i); the phrase is matched against the object labels.
- :class:`DetectorLocator`: an open-vocabulary detector of transformers (OWLv2, OWL-ViT, Grounding DINO)
  loaded by Hub id or folder. Its best box for the phrase becomes a point set on the depth map: the box's
  pixels that stand above the support plane fitted (RANSAC) to a ring of pixels around the box.

Also here: the instruction parser that decides the target and place phrases, and the pure geometry both
need (back-projection of a depth map, RANSAC plane fit). Camera frame: OpenCV axes, metres; pixel (i, j)
has its centre at (u, v) = (j + 0.5, i + 0.5), as everywhere in this project.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
import torch

from lerobot_gstvla.model.geometry import backproject

# Words that end the noun phrase of an object in an instruction ("the red cube *and* move it *to* ...").
_STOP_WORDS = r"and|to|on|onto|in|into|of|at|from|with|near|inside|then|,|\."
_PLACE_PREPOSITIONS = r"to|on|onto|in|into|inside|at|near"


def parse_instruction(text: str) -> tuple[str | None, str | None]:
    """Instruction -> (target phrase, place phrase); None where the instruction names none.

    The target is the first "the <words>" phrase, cut at the first stop word; the place is the first
    "<to|on|onto|in|into|...> the <words>" phrase after it. E.g. "pick up the red cube and move it to
    the purple target" -> ("red cube", "purple target"); "put the black bowl on the plate" ->
    ("black bowl", "plate").
    """
    words = text.lower().replace(",", " , ").replace(".", " . ").split()
    target, place, i = None, None, 0
    while i < len(words):
        if words[i] == "the" and target is None:
            phrase, i = _phrase(words, i + 1)
            target = phrase or None
            continue
        if (
            target is not None
            and re.fullmatch(_PLACE_PREPOSITIONS, words[i])
            and i + 1 < len(words)
            and words[i + 1] == "the"
        ):
            phrase, _ = _phrase(words, i + 2)
            place = phrase or None
            break
        i += 1
    return target, place


def _phrase(words: list[str], start: int) -> tuple[str, int]:
    end = start
    while end < len(words) and not re.fullmatch(_STOP_WORDS, words[end]):
        end += 1
    return " ".join(words[start:end]), end


# ---- geometry ---------------------------------------------------------------------------------------


def backproject_depth(depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) metres (0 / non-finite = invalid), K (3, 3) -> points (H, W, 3), valid (H, W):
    :func:`lerobot_gstvla.model.geometry.backproject` on one image, in float64 NumPy."""
    d = torch.as_tensor(np.asarray(depth, np.float64))[None, None]
    points, valid = backproject(d, torch.as_tensor(np.asarray(K, np.float64))[None])
    return points[0].numpy(), valid[0].numpy()


@dataclass(frozen=True)
class Plane:
    """n . p + d = 0 with unit n oriented towards the camera (d > 0): n is "up" for a table seen from above."""

    normal: np.ndarray  # (3,)
    offset: float

    def height(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (...,) of points (..., 3) from the plane, positive on the camera's side."""
        return np.asarray(points) @ self.normal + self.offset


def fit_plane(
    points: np.ndarray, inlier_m: float = 0.005, iterations: int = 200, min_inliers: int = 20, seed: int = 0
) -> Plane | None:
    """RANSAC plane through points (N, 3), refined by least squares on the inliers; None if too few."""
    pts = np.asarray(points, np.float64)
    if len(pts) < max(3, min_inliers):
        return None
    rng = np.random.default_rng(seed)
    best = None
    for _ in range(iterations):
        a, b, c = pts[rng.choice(len(pts), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-12:
            continue
        n /= np.linalg.norm(n)
        inliers = np.abs((pts - a) @ n) < inlier_m
        if best is None or inliers.sum() > best.sum():
            best = inliers
    if best is None or best.sum() < min_inliers:
        return None
    inl = pts[best]
    centre = inl.mean(0)
    normal = np.linalg.svd(inl - centre, full_matrices=False)[2][-1]  # direction of least variance
    offset = -float(normal @ centre)
    return Plane(normal, offset) if offset > 0 else Plane(-normal, -offset)


def ring(mask: np.ndarray, width: int) -> np.ndarray:
    """Pixels within ``width`` (Chebyshev) of the mask but not in it: (H, W) bool."""
    grown = mask.copy()
    for _ in range(width):
        g = grown.copy()
        g[1:] |= grown[:-1]
        g[:-1] |= grown[1:]
        g[:, 1:] |= grown[:, :-1]
        g[:, :-1] |= grown[:, 1:]
        grown = g
    return grown & ~mask


def support_plane(
    points: np.ndarray, valid: np.ndarray, region: np.ndarray, width: int, exclude: np.ndarray | None = None
) -> Plane | None:
    """The plane the region stands on: RANSAC on a ring of ``width`` pixels around it (minus ``exclude``)."""
    around = ring(region, width) & valid
    if exclude is not None:
        around &= ~exclude
    return fit_plane(points[around])


def box_to_mask(
    box: tuple[float, float, float, float],
    points: np.ndarray,
    valid: np.ndarray,
    ring_width: int,
    min_height_m: float,
    join_m: float = 0.015,
) -> np.ndarray | None:
    """Detector box (x0, y0, x1, y1) pixels -> mask of the object's pixels in it.

    The box holds the object and the surface behind it; the surface is the plane fitted to a ring of
    pixels around the box, and the object is the largest connected surface (neighbours within ``join_m``
    in 3D) of what stands more than ``min_height_m`` above it (towards the camera). None when no plane can
    be fitted or nothing stands above it.
    """
    h, w = valid.shape
    x0, y0, x1, y1 = box
    c0, c1 = int(np.clip(np.floor(x0), 0, w)), int(np.clip(np.ceil(x1), 0, w))
    r0, r1 = int(np.clip(np.floor(y0), 0, h)), int(np.clip(np.ceil(y1), 0, h))
    if c1 <= c0 or r1 <= r0:
        return None
    inside = np.zeros((h, w), bool)
    inside[r0:r1, c0:c1] = True
    plane = support_plane(points, valid, inside, ring_width)
    if plane is None:
        return None
    above = inside & valid & (plane.height(points) > min_height_m)
    if not above.any():
        return None
    labels = surface_components(points, above, join_m)
    counts = np.bincount(labels[above])
    return labels == int(np.argmax(counts))  # the largest surface: an occluder in the box is cut off


def surface_components(points: np.ndarray, mask: np.ndarray, join_m: float) -> np.ndarray:
    """Labels (H, W) of the 4-connected pixel regions of ``mask`` whose neighbouring points are within
    ``join_m`` in 3D; -1 outside the mask. A depth jump (an object in front of another) separates regions."""
    h, w = mask.shape
    labels = np.where(mask, np.arange(h * w).reshape(h, w), h * w)
    links = []  # (a, b) index pairs of joined neighbours
    for dy, dx in ((0, 1), (1, 0)):
        a = mask[: h - dy, : w - dx] & mask[dy:, dx:]
        a &= np.linalg.norm(points[: h - dy, : w - dx] - points[dy:, dx:], axis=-1) < join_m
        ys, xs = np.nonzero(a)
        links.append((ys * w + xs, (ys + dy) * w + xs + dx))
    flat = labels.reshape(-1)
    while True:  # propagate the smallest index along the links until nothing changes
        before = flat.copy()
        for a, b in links:
            low = np.minimum(flat[a], flat[b])
            np.minimum.at(flat, a, low)
            np.minimum.at(flat, b, low)
        if np.array_equal(before, flat):
            break
    return np.where(mask, flat.reshape(h, w), -1)


def box_centre_point(
    box: tuple[float, float, float, float], points: np.ndarray, valid: np.ndarray
) -> np.ndarray:
    """Median 3D point (3,) of the middle third of a box (x0, y0, x1, y1); NaN when it has no valid depth."""
    h, w = valid.shape
    x0, y0, x1, y1 = box
    rows = slice(int(np.clip((2 * y0 + y1) / 3, 0, h - 1)), int(np.clip(np.ceil((y0 + 2 * y1) / 3), 1, h)))
    cols = slice(int(np.clip((2 * x0 + x1) / 3, 0, w - 1)), int(np.clip(np.ceil((x0 + 2 * x1) / 3), 1, w)))
    centre = points[rows, cols][valid[rows, cols]]
    return np.median(centre, axis=0) if len(centre) else np.full(3, np.nan)


# ---- locators ---------------------------------------------------------------------------------------


class SegmentationLocator:
    """Masks from the simulator's instance segmentation (id i + 1 = object i), the phrase matched to labels."""

    def __init__(self, labels: list[str] | dict[str, list[str]]):
        # names of ids 1..n: one list for every frame, or one list per instruction (as gstvla-record
        # stores them in the segmentation feature's info["labels"])
        self.labels = labels

    def labels_for(self, instruction: str) -> list[str]:
        if not isinstance(self.labels, dict):
            return list(self.labels)
        if instruction not in self.labels:
            raise ValueError(
                f"instruction {instruction!r} has no segmentation labels (the dataset names those of "
                f"{sorted(self.labels)}); give the names of ids 1..n as --segmentation.labels='[\"red cube\", ...]'"
            )
        return self.labels[instruction]

    def object_index(self, phrase: str, instruction: str) -> int | None:
        labels = self.labels_for(instruction)
        matches = [i for i, name in enumerate(labels) if name.lower() == phrase.lower()]
        if len(matches) > 1:
            raise ValueError(
                f"phrase {phrase!r} of instruction {instruction!r} names {len(matches)} of the "
                f"segmentation labels {labels}; fix --segmentation.labels"
            )
        return matches[0] if matches else None  # None: the instruction names no segmented object (reach)

    def mask(self, segmentation: np.ndarray, phrase: str, instruction: str) -> np.ndarray | None:
        """Segmentation (H, W) integer ids -> (H, W) mask of the object the phrase names, None if absent."""
        index = self.object_index(phrase, instruction)
        if index is None:
            return None
        mask = np.asarray(segmentation) == index + 1
        return mask if mask.any() else None


class DetectorLocator:
    """Open-vocabulary detector of transformers by Hub id or folder; its best box becomes a depth point set."""

    def __init__(
        self, name: str, threshold: float, ring_fraction: float, min_height_m: float, device: str = "cpu"
    ):
        import torch
        from transformers import AutoModelForZeroShotObjectDetection, AutoProcessor

        try:
            self.processor = AutoProcessor.from_pretrained(name)
            self.model = AutoModelForZeroShotObjectDetection.from_pretrained(name).to(device).eval()
        except OSError as err:
            raise RuntimeError(
                f"--detector.name={name!r} could not be loaded ({err}); give a local folder or a Hub "
                "id of an open-vocabulary detector (e.g. google/owlv2-base-patch16-ensemble, "
                "IDEA-Research/grounding-dino-tiny) that is in the cache or reachable"
            ) from err
        self.torch, self.device = torch, device
        self.threshold, self.ring_fraction, self.min_height_m = threshold, ring_fraction, min_height_m
        self.model_type = self.model.config.model_type

    def detect(self, rgb: np.ndarray, phrases: list[str]) -> list[tuple[tuple[float, ...], float] | None]:
        """RGB (H, W, 3) uint8 -> per phrase, (best box (x0, y0, x1, y1) in pixels, score) above the threshold,
        or None. OWL models take every phrase in one pass; Grounding DINO one pass per phrase."""
        h, w = rgb.shape[:2]
        if self.model_type.startswith("owl"):
            result = self._run(
                rgb, [list(phrases)], (max(h, w), max(h, w))
            )  # OWL pads to a square, bottom / right
            return [self._best(result, result["labels"] == k) for k in range(len(phrases))]
        out = []
        for phrase in phrases:  # Grounding DINO's "a cat." prompt format
            result = self._run(rgb, phrase.lower().rstrip(".") + ".", (h, w))
            out.append(self._best(result, self.torch.ones_like(result["scores"], dtype=self.torch.bool)))
        return out

    def _run(self, rgb: np.ndarray, text, size: tuple[int, int]) -> dict:
        inputs = self.processor(images=rgb, text=text, return_tensors="pt").to(self.device)
        with self.torch.no_grad():
            outputs = self.model(**inputs)
        return self.processor.post_process_grounded_object_detection(
            outputs, threshold=self.threshold, target_sizes=[size]
        )[0]

    @staticmethod
    def _best(result: dict, keep) -> tuple[tuple[float, ...], float] | None:
        if not bool(keep.any()):
            return None
        scores = result["scores"].masked_fill(~keep, -1.0)
        best = int(scores.argmax())
        return tuple(float(x) for x in result["boxes"][best]), float(result["scores"][best])

    def box_mask(self, box: tuple[float, ...], points: np.ndarray, valid: np.ndarray) -> np.ndarray | None:
        """A detected box -> the object's mask on the depth map (:func:`box_to_mask`)."""
        width = max(2, round(self.ring_fraction * min(valid.shape)))
        return box_to_mask(box, points, valid, width, self.min_height_m)
