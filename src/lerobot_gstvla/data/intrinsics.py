"""Pinhole intrinsics K per camera, attached to a LeRobot dataset on disk (``gstvla-intrinsics``).

LeRobot 0.7.1's recorder stores no camera intrinsics, so K lives in the dataset's ``meta/info.json``,
in the ``info`` dict of the camera's RGB feature ``observation.images.<cam>``:

- ``info["camera.intrinsics"]``: ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (floats), in pixels of the
  image as stored, i.e. of the feature's ``shape`` (H, W, 3);
- ``info["camera.intrinsics_source"]``: where K came from, e.g. ``"fov 69.4 deg (vertical)"``;
- on the depth feature ``observation.images.<cam>_depth`` (when the dataset has one), optionally
  ``info["camera.depth_scale"]``: metres per raw depth unit as the sensor reports it (0.001 for a
  RealSense D435 / D455, 0.0001 for a D405).

Conventions. K maps a camera-frame point (x, y, z) (OpenCV axes: x right, y down, z forward) to the
pixel u = fx * x / z + cx, v = fy * y / z + cy. Pixel coordinates have pixel edges at integers: pixel
(i, j) (row i, column j) covers [j, j + 1) x [i, i + 1), its centre at (j + 0.5, i + 0.5). In that
convention a resize by s scales every coordinate, u' = s * u, which is how ``cv2.resize`` and
``torch.nn.functional.interpolate`` (``align_corners=False``) sample and how
:func:`lerobot_gstvla.model.geometry.resize_intrinsics` moves K.

Sources: a field of view (:func:`from_fov`) here; an OpenCV calibration file, a ROS ``sensor_msgs/CameraInfo``
YAML and a RealSense dump in :mod:`lerobot_gstvla.data.calibration`. Each returns a
:class:`CameraIntrinsics` at the resolution it was calibrated for; :func:`attach` rescales it to the
stored images (:func:`rescale_to`) and writes it. Distortion coefficients are never part of K: GST-VLA
assumes undistorted or mildly distorted images.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_gstvla.keys import (
    DEPTH_SUFFIX,
    INFO_DEPTH_SCALE,
    INFO_INTRINSICS,
    INFO_INTRINSICS_SOURCE,
    OBS_IMAGES,
)

# The info.json contract (lerobot_gstvla.keys will hold these; the values are the contract).
IMAGES_PREFIX = f"{OBS_IMAGES}."

ASPECT_TOLERANCE = 0.005  # relative difference of W/H under which a resize is assumed (0.5 percent)
D405_DEPTH_SCALE = 1e-4  # m per unit: the RealSense D405's default depth units (0.1 mm)


@dataclass(frozen=True, eq=False)
class CameraIntrinsics:
    """Pinhole K (3, 3) float64 in pixels of an image of ``height`` x ``width`` pixels.

    ``source`` says where K came from; ``depth_scale`` is metres per raw depth unit when the source
    gives one (None otherwise). K is checked on construction: finite, fx, fy > 0, no skew, last row
    [0, 0, 1].
    """

    K: np.ndarray  # (3, 3) float64, pixels
    height: int  # H, pixels
    width: int  # W, pixels
    source: str
    depth_scale: float | None = None  # m per raw depth unit

    def __post_init__(self) -> None:
        K = np.array(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"{self.source}: K must be a finite 3 x 3 matrix, got {K.tolist()}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[0, 1] != 0 or K[1, 0] != 0 or K[2].tolist() != [0, 0, 1]:
            raise ValueError(
                f"{self.source}: K = {K.tolist()} is not a pinhole [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] "
                "with fx, fy > 0"
            )
        if int(self.height) <= 0 or int(self.width) <= 0:
            raise ValueError(f"{self.source}: image size {self.width}x{self.height} must be positive")
        check_depth_scale(self.depth_scale, self.source)
        K.flags.writeable = False
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "width", int(self.width))

    @property
    def size(self) -> str:
        """``"WxH"``, the way camera tools name a resolution."""
        return f"{self.width}x{self.height}"

    def as_list(self) -> list[list[float]]:
        """K as nested python floats, the info.json form."""
        return [[float(v) for v in row] for row in self.K]


def pinhole(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """K (3, 3) float64 = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (pixels)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def check_depth_scale(depth_scale: float | None, what: str) -> None:
    if depth_scale is not None and not (math.isfinite(depth_scale) and depth_scale > 0):
        raise ValueError(
            f"{what}: depth scale {depth_scale} must be > 0 metres per raw depth unit (D435: 0.001)"
        )


# --- field of view -------------------------------------------------------------------------------------


def from_fov(fov_deg: float, height: int, width: int, axis: str = "vertical") -> CameraIntrinsics:
    """K of an ideal pinhole with a field of view ``fov_deg`` along ``axis`` at H x W pixels.

    Square pixels (fx = fy = f), principal point at the image centre (cx, cy) = (W / 2, H / 2), and
    f = (L / 2) / tan(fov / 2) with L the image extent along ``axis``: H ("vertical"), W ("horizontal")
    or sqrt(W^2 + H^2) ("diagonal").
    """
    extents = {"vertical": height, "horizontal": width, "diagonal": math.hypot(width, height)}
    if axis not in extents:
        raise ValueError(f"fov axis {axis!r}: give one of {sorted(extents)}")
    if not 0.0 < fov_deg < 180.0:
        raise ValueError(f"fov {fov_deg} deg: a pinhole's field of view is in (0, 180) degrees")
    f = (extents[axis] / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    return CameraIntrinsics(
        pinhole(f, f, width / 2.0, height / 2.0), height, width, f"fov {fov_deg:g} deg ({axis})"
    )


# --- OpenCV calibration file ---------------------------------------------------------------------------


def same_aspect(w: int, h: int, w2: int, h2: int) -> bool:
    """W / H equal within ASPECT_TOLERANCE (relative)."""
    return abs((w / h) / (w2 / h2) - 1.0) <= ASPECT_TOLERANCE


def rescale_to(intr: CameraIntrinsics, height: int, width: int) -> CameraIntrinsics:
    """K for the same camera's images resized to ``height`` x ``width`` (H', W').

    With sx = W' / W and sy = H' / H: fx' = sx * fx, cx' = sx * cx, fy' = sy * fy, cy' = sy * cy. This
    is exact with pixel edges at integers (pixel centres at half-integers, the module's convention, as
    ``cv2.resize`` and LeRobot's image resizing sample); for a K calibrated with pixel centres at integers
    (OpenCV's calibrateCamera) the exact c' is s * (c + 0.5) - 0.5, a difference of 0.5 * (1 - s) pixels,
    a quarter pixel when halving. A resize keeps the aspect ratio: another one (beyond
    ASPECT_TOLERANCE) means a crop or a wrong K, and is a ValueError naming both resolutions.
    """
    height, width = int(height), int(width)
    if (height, width) == (intr.height, intr.width):
        return intr
    if height <= 0 or width <= 0:
        raise ValueError(f"stored image size {width}x{height} must be positive")
    if not same_aspect(intr.width, intr.height, width, height):
        raise ValueError(
            f"K is for {intr.size} but the stored images are {width}x{height}: a crop? give K for the "
            "stored images"
        )
    sx, sy = width / intr.width, height / intr.height
    K = intr.K * np.array([[sx], [sy], [1.0]])  # rows 0 and 1 scaled: (fx, cx) by sx, (fy, cy) by sy
    source = f"{intr.source} rescaled to {width}x{height}"
    return CameraIntrinsics(K, height, width, source, intr.depth_scale)


# --- the dataset ---------------------------------------------------------------------------------------


def _is_depth_map(feature: Mapping) -> bool:
    """LeRobot's depth marker: ``info.is_depth_map`` (or the legacy ``video.is_depth_map``)."""
    info = feature.get("info") or {}
    video_info = feature.get("video_info") or {}
    return bool(
        info.get("is_depth_map") or info.get("video.is_depth_map") or video_info.get("video.is_depth_map")
    )


def rgb_cameras(features: Mapping[str, Mapping]) -> list[str]:
    """Names of the RGB cameras of a features dict: ``observation.images.<cam>``, not depth maps."""
    return [
        key[len(IMAGES_PREFIX) :]
        for key, ft in features.items()
        if key.startswith(IMAGES_PREFIX) and ft.get("dtype") in ("image", "video") and not _is_depth_map(ft)
    ]


def rgb_feature(features: Mapping[str, Mapping], camera: str) -> Mapping:
    """The feature of ``observation.images.<camera>``; KeyError naming the cameras when absent."""
    key = IMAGES_PREFIX + camera
    if key not in features:
        raise KeyError(
            f"camera {camera!r}: the dataset has no feature {key}; its cameras: {rgb_cameras(features)} "
            "(give --camera=<one of them>)"
        )
    feature = features[key]
    if _is_depth_map(feature) or feature.get("dtype") not in ("image", "video"):
        raise ValueError(
            f"{key} is not an RGB camera (a depth map or not an image); give the RGB camera, one of "
            f"{rgb_cameras(features)}"
        )
    return feature


def stored_size(feature: Mapping) -> tuple[int, int]:
    """(H, W) of a camera feature's ``shape``, read by its ``names`` (LeRobot: height, width, channels)."""
    shape, names = list(feature["shape"]), list(feature.get("names") or [])
    if "height" in names and "width" in names:
        return int(shape[names.index("height")]), int(shape[names.index("width")])
    return int(shape[0]), int(shape[1])  # LeRobot stores (H, W, C)


def _info_path(root: str | Path) -> Path:
    path = Path(root) / "meta" / "info.json"
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: missing; --dataset.root must be a LeRobot dataset directory (the one holding meta/)"
        )
    return path


def read_info(root: str | Path) -> dict:
    """The dataset's ``meta/info.json``."""
    return json.loads(_info_path(root).read_text())


def stored_image_size(root: str | Path, camera: str) -> tuple[int, int]:
    """(H, W) of the images stored for ``camera`` in the dataset at ``root``."""
    return stored_size(rgb_feature(read_info(root)["features"], camera))


def _write_json_atomic(path: Path, data: dict) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same directory and os.replace."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=4, ensure_ascii=False)  # LeRobot's write_json layout
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def attach(
    root: str | Path, camera: str, intr: CameraIntrinsics, depth_scale: float | None = None
) -> np.ndarray:
    """Write K of ``camera`` (rescaled to its stored images) into the dataset's ``meta/info.json``.

    Sets ``camera.intrinsics`` and ``camera.intrinsics_source`` in the ``info`` of
    ``observation.images.<camera>`` and, when the dataset has ``observation.images.<camera>_depth``,
    ``camera.depth_scale`` (m per raw unit) from ``depth_scale`` or else ``intr.depth_scale`` when
    either is given. A ``depth_scale`` passed for a camera without a depth feature is a ValueError;
    nothing is written then. Returns the written K (3, 3) float64 in stored pixels.
    """
    path = _info_path(root)
    info = json.loads(path.read_text())
    features = info["features"]
    feature = rgb_feature(features, camera)
    H, W = stored_size(feature)
    scaled = rescale_to(intr, H, W)
    depth_key = IMAGES_PREFIX + camera + DEPTH_SUFFIX
    check_depth_scale(depth_scale, "depth_scale")
    if depth_scale is not None and depth_key not in features:
        raise ValueError(
            f"a depth scale was given but the dataset has no {depth_key} to record it on; its features: "
            f"{sorted(k for k in features if k.startswith(IMAGES_PREFIX))}"
        )
    feature["info"] = {
        **(feature.get("info") or {}),
        INFO_INTRINSICS: scaled.as_list(),
        INFO_INTRINSICS_SOURCE: scaled.source,
    }
    scale = depth_scale if depth_scale is not None else intr.depth_scale
    if scale is not None and depth_key in features:
        depth = features[depth_key]
        depth["info"] = {**(depth.get("info") or {}), INFO_DEPTH_SCALE: float(scale)}
    _write_json_atomic(path, info)
    return np.array(scaled.K)


def read_attached(features: Mapping[str, Mapping], camera: str) -> tuple[list[list[float]], str] | None:
    """(K as nested floats, source) of ``camera`` in a features dict (as in info.json), else None."""
    info = (features.get(IMAGES_PREFIX + camera) or {}).get("info") or {}
    if INFO_INTRINSICS not in info:
        return None
    K = info[INFO_INTRINSICS]
    if np.asarray(K, dtype=np.float64).shape != (3, 3):
        raise ValueError(
            f"{IMAGES_PREFIX}{camera}: info[{INFO_INTRINSICS!r}] = {K} is not 3 x 3; rewrite it with "
            "gstvla-intrinsics"
        )
    return [[float(v) for v in row] for row in K], str(info.get(INFO_INTRINSICS_SOURCE, "unknown"))
