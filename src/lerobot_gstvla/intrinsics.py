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

Sources: a field of view (:func:`from_fov`), an OpenCV calibration file (:func:`from_opencv`), a ROS
``sensor_msgs/CameraInfo`` YAML (:func:`from_ros_camera_info`), a RealSense dump (``rs-enumerate-devices
-c`` text or a JSON of the SDK's ``rs.intrinsics``, :func:`from_realsense`). Each returns a
:class:`CameraIntrinsics` at the resolution it was calibrated for; :func:`attach` rescales it to the
stored images (:func:`rescale_to`) and writes it. Distortion coefficients are never part of K: GST-VLA
assumes undistorted or mildly distorted images.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_gstvla.keys import (
    DEPTH_SUFFIX,
    INFO_DEPTH_SCALE,
    INFO_INTRINSICS,
    INFO_INTRINSICS_SOURCE,
    OBS_IMAGES,
)

logger = logging.getLogger(__name__)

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
        _check_depth_scale(self.depth_scale, self.source)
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


def _check_depth_scale(depth_scale: float | None, what: str) -> None:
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


def _existing(path: str | Path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such calibration file")
    return path


def _fs_first(fs: Any, names: Sequence[str]) -> Any | None:
    """The first non-empty node of ``names`` in an open cv2.FileStorage, else None."""
    for name in names:
        node = fs.getNode(name)
        if not node.empty():
            return node
    return None


def _fs_numbers(node: Any) -> list[float]:
    """The numbers of a FileStorage node: a matrix, a sequence or a scalar."""
    if node.isSeq():
        return [node.at(i).real() for i in range(node.size())]
    if node.isMap():
        mat = node.mat()
        return [] if mat is None else mat.astype(np.float64).ravel().tolist()
    return [node.real()]


def _opencv_size(fs: Any, path: Path) -> tuple[int, int]:
    """(H, W) from ``image_width`` / ``image_height`` or ``image_size`` ([W, H], cv::Size order)."""
    w, h = _fs_first(fs, ["image_width"]), _fs_first(fs, ["image_height"])
    if w is not None and h is not None:
        return int(h.real()), int(w.real())
    size = _fs_first(fs, ["image_size", "imageSize"])
    if size is not None and len(_fs_numbers(size)) == 2:
        W, H = _fs_numbers(size)
        return int(H), int(W)
    raise ValueError(
        f"{path}: no image size; the file needs image_width and image_height (or image_size: [W, H]), "
        "the resolution K was calibrated at"
    )


def from_opencv(path: str | Path) -> CameraIntrinsics:
    """K from an OpenCV calibration file written by ``cv2.FileStorage`` (YAML or XML).

    Reads ``camera_matrix`` (or ``K`` / ``cameraMatrix``), a 3 x 3 matrix, and the calibrated size
    from ``image_width`` / ``image_height`` or ``image_size`` ([W, H]), as OpenCV's calibration sample
    writes them. ``distortion_coefficients`` (or ``D`` / ``dist_coeffs``) are read but not applied:
    GST-VLA assumes undistorted or mildly distorted images (a warning is logged when they are not 0).
    """
    import cv2

    path = _existing(path)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise ValueError(f"{path}: not a cv2.FileStorage YAML / XML file")
        node = _fs_first(fs, ["camera_matrix", "K", "cameraMatrix"])
        if node is None:
            raise ValueError(
                f"{path}: no camera_matrix (or K) node; write K with fs.write('camera_matrix', K)"
            )
        values = _fs_numbers(node)
        if len(values) != 9:
            raise ValueError(f"{path}: camera_matrix has {len(values)} values, expected 3 x 3 = 9")
        H, W = _opencv_size(fs, path)
        dist = _fs_first(fs, ["distortion_coefficients", "D", "dist_coeffs", "distCoeffs"])
        _warn_distortion(path, [] if dist is None else _fs_numbers(dist))
    finally:
        fs.release()
    K = np.asarray(values, dtype=np.float64).reshape(3, 3)
    return CameraIntrinsics(K, H, W, f"opencv {path.name} {W}x{H}")


def _warn_distortion(path: Path, coeffs: Sequence[float]) -> None:
    if any(abs(c) > 0 for c in coeffs):
        logger.warning(
            "%s: distortion coefficients %s are not applied; GST-VLA assumes undistorted or mildly "
            "distorted images",
            path,
            [round(float(c), 6) for c in coeffs],
        )


# --- ROS sensor_msgs/CameraInfo ------------------------------------------------------------------------


def _first_yaml_mapping(path: Path) -> dict:
    """The first mapping document of a YAML file (``rostopic echo`` separates messages with ``---``)."""
    import yaml

    try:
        docs = list(yaml.safe_load_all(path.read_text()))
    except yaml.YAMLError as e:
        raise ValueError(f"{path}: not valid YAML ({e})") from e
    for doc in docs:
        if isinstance(doc, dict):
            return doc
    raise ValueError(f"{path}: no YAML mapping in the file; expected a sensor_msgs/CameraInfo")


def _ros_matrix(msg: Mapping, path: Path) -> list[float]:
    """The 9 values of K: ``camera_matrix: {rows, cols, data}`` or the message's flat ``K`` / ``k``."""
    if "camera_matrix" in msg:
        cm = msg["camera_matrix"]
        data = cm.get("data") if isinstance(cm, dict) else cm
        if isinstance(cm, dict) and (cm.get("rows", 3), cm.get("cols", 3)) != (3, 3):
            raise ValueError(f"{path}: camera_matrix is {cm.get('rows')} x {cm.get('cols')}, expected 3 x 3")
    else:
        data = msg.get("K", msg.get("k"))
    if data is None:
        raise ValueError(
            f"{path}: no camera_matrix (camera_calibration file) nor K / k (CameraInfo message); "
            f"the file has {sorted(msg)}"
        )
    flat = np.asarray(data, dtype=np.float64).ravel()
    if flat.size != 9:
        raise ValueError(f"{path}: K has {flat.size} values, expected 3 x 3 = 9")
    return flat.tolist()


def from_ros_camera_info(path: str | Path) -> CameraIntrinsics:
    """K from a ROS ``sensor_msgs/CameraInfo`` YAML.

    Either the file ``camera_calibration`` writes (``image_width``, ``image_height``,
    ``camera_matrix: {rows: 3, cols: 3, data: [9]}``) or an echoed message (``width``, ``height`` and
    the row-major flat ``K``, ROS 1, or ``k``, ROS 2). The distortion (``D`` / ``d`` /
    ``distortion_coefficients``) is not applied: GST-VLA assumes undistorted or mildly distorted images.
    """
    path = _existing(path)
    msg = _first_yaml_mapping(path)
    W = msg.get("image_width", msg.get("width"))
    H = msg.get("image_height", msg.get("height"))
    if not W or not H:
        raise ValueError(
            f"{path}: no image size; a CameraInfo has image_width / image_height (or width / height) > 0"
        )
    values = _ros_matrix(msg, path)
    dist = msg.get("distortion_coefficients", msg.get("D", msg.get("d")))
    if isinstance(dist, dict):
        dist = dist.get("data")
    _warn_distortion(path, list(dist or []))
    K = np.asarray(values, dtype=np.float64).reshape(3, 3)
    return CameraIntrinsics(K, int(H), int(W), f"ros {path.name} {int(W)}x{int(H)}")


# --- RealSense -----------------------------------------------------------------------------------------

# `rs-enumerate-devices -c`: ' Intrinsic of "Color" / 640x480 / {YUYV/RGB8/...}' then "  Width: \t640" ...
_RS_BLOCK = re.compile(r'^\s*Intrinsic of "(?P<stream>[^"]+)"\s*/\s*(?P<w>\d+)x(?P<h>\d+)', re.MULTILINE)
_RS_FIELD = re.compile(r"^\s*(Width|Height|PPX|PPY|Fx|Fy):\s*(\S+)", re.MULTILINE)
_RS_NAME = re.compile(r"^\s*Name\s*:\s*(.+?)\s*$", re.MULTILINE)
# `rs-enumerate-devices -o`: "    Depth Units    : 0.0001... 0.01   1e-06 0.001" (min... max step default)
_RS_DEPTH_UNITS = re.compile(r"^\s*Depth Units\s*:\s*(.+?)\s*$", re.MULTILINE)
_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


@dataclass(frozen=True)
class _RSProfile:
    """One stream resolution of a RealSense dump (pixels)."""

    stream: str
    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float


def _rs_text_profiles(text: str) -> list[_RSProfile]:
    """The intrinsics blocks of ``rs-enumerate-devices -c`` output, in file order."""
    starts = list(_RS_BLOCK.finditer(text))
    profiles = []
    for i, m in enumerate(starts):
        body = text[m.end() : starts[i + 1].start() if i + 1 < len(starts) else len(text)]
        body = body.split("\n\n", 1)[0]  # a block ends at its blank line
        fields = dict(_RS_FIELD.findall(body))
        if not {"PPX", "PPY", "Fx", "Fy"} <= fields.keys():
            continue  # "Intrinsic NOT available!"
        w, h = int(fields.get("Width", m["w"])), int(fields.get("Height", m["h"]))
        floats = {k: float(fields[k]) for k in ("Fx", "Fy", "PPX", "PPY")}
        profiles.append(
            _RSProfile(m["stream"], w, h, floats["Fx"], floats["Fy"], floats["PPX"], floats["PPY"])
        )
    return profiles


def _rs_text_depth_units(text: str) -> float | None:
    """Depth units (m) of an options listing: the default, the last number of the line, else None."""
    m = _RS_DEPTH_UNITS.search(text)
    numbers = _NUMBER.findall(m.group(1)) if m else []
    return float(numbers[-1]) if numbers else None


def _rs_json_profile(d: Mapping, stream: str, path: Path) -> _RSProfile:
    missing = [k for k in ("width", "height", "ppx", "ppy", "fx", "fy") if k not in d]
    if missing:
        raise ValueError(f"{path}: rs.intrinsics object without {missing}; it has {sorted(d)}")
    return _RSProfile(
        str(d.get("stream", stream)),
        int(d["width"]),
        int(d["height"]),
        float(d["fx"]),
        float(d["fy"]),
        float(d["ppx"]),
        float(d["ppy"]),
    )


def _rs_json(path: Path, stream: str) -> tuple[list[_RSProfile], float | None, str | None]:
    """Profiles, depth scale and device name of a JSON of ``rs.intrinsics`` fields.

    One object ``{width, height, ppx, ppy, fx, fy, model, coeffs[, depth_scale][, name]}``, a list of
    them (each with an optional ``stream``), or a mapping stream name -> object or list, with optional
    top-level ``depth_scale`` and ``name`` (``{"Color": {...}, "depth_scale": 0.001}``).
    """
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    meta = data if isinstance(data, dict) else {}
    if isinstance(data, dict) and "fx" not in data:
        groups = {k: v for k, v in data.items() if isinstance(v, dict | list)}
    else:
        groups = {stream: data}
    objects = [
        (name, d) for name, group in groups.items() for d in (group if isinstance(group, list) else [group])
    ]
    profiles = [_rs_json_profile(d, name, path) for name, d in objects if isinstance(d, dict)]
    dicts = [d for _, d in objects if isinstance(d, dict)]
    scale = meta.get("depth_scale", next((d["depth_scale"] for d in dicts if "depth_scale" in d), None))
    name = meta.get("name", next((d["name"] for d in dicts if "name" in d), None))
    return profiles, None if scale is None else float(scale), name


def _same_aspect(w: int, h: int, w2: int, h2: int) -> bool:
    """W / H equal within ASPECT_TOLERANCE (relative)."""
    return abs((w / h) / (w2 / h2) - 1.0) <= ASPECT_TOLERANCE


def _pick_profile(
    profiles: list[_RSProfile], stream: str, width: int | None, height: int | None, path: Path
) -> _RSProfile:
    """The stream's profile of exactly width x height, else the largest of the same aspect ratio."""
    of_stream = [p for p in profiles if p.stream == stream]
    listing = ", ".join(sorted({f'"{p.stream}" {p.width}x{p.height}' for p in profiles})) or "none"
    if not of_stream:
        raise ValueError(f'{path}: no intrinsics of stream "{stream}"; the file has: {listing}')
    if width is None or height is None:
        if len(of_stream) == 1:
            return of_stream[0]
        raise ValueError(
            f"{path}: several resolutions of {stream}; give width and height. The file has: {listing}"
        )
    exact = [p for p in of_stream if (p.width, p.height) == (width, height)]
    same = sorted(
        (p for p in of_stream if _same_aspect(p.width, p.height, width, height)),
        key=lambda p: p.width * p.height,
        reverse=True,
    )
    if exact or same:
        return (exact or same)[0]
    raise ValueError(
        f'{path}: no "{stream}" intrinsics at {width}x{height} or its aspect ratio; the file has: {listing}'
    )


def from_realsense(
    path: str | Path, stream: str = "Color", width: int | None = None, height: int | None = None
) -> CameraIntrinsics:
    """K of one stream of a RealSense, from ``rs-enumerate-devices -c`` output or an SDK JSON.

    The text has a block per stream and resolution (``Intrinsic of "Color" / 640x480 / {...}`` then
    ``Width``, ``Height``, ``PPX``, ``PPY``, ``Fx``, ``Fy``, ``Distortion``, ``Coeffs``): K = [[Fx, 0, PPX],
    [0, Fy, PPY], [0, 0, 1]]; the SDK gives PPX, PPY as pixel offsets from the image's left / top edge,
    this module's convention. Give the dump of one device (the first device name is the one read). The block picked: the one of ``width`` x ``height`` (pass the stored images' size), else the
    largest of the same aspect ratio (rescaled later by :func:`rescale_to`); none is an error listing
    the file's streams. Depth scale: the JSON's ``depth_scale``, else the text's "Depth Units" option
    (``rs-enumerate-devices -o``, its default column), else 0.0001 m for a device named D405 (its
    default depth units), else None. The distortion is not applied: GST-VLA assumes undistorted or
    mildly distorted images (the RealSense colour streams are close to it).
    """
    path = _existing(path)
    text = path.read_text(errors="replace").replace("\r\n", "\n")
    if text.lstrip().startswith(("{", "[")):
        profiles, depth_scale, name = _rs_json(path, stream)
        scale_note = None if depth_scale is None else f"depth_scale {depth_scale:g} m"
    else:
        profiles = _rs_text_profiles(text)
        names = _RS_NAME.findall(text)
        name = names[0] if names else None
        depth_scale = _rs_text_depth_units(text)
        scale_note = None if depth_scale is None else f"Depth Units {depth_scale:g} m"
    if not profiles:
        raise ValueError(
            f"{path}: no intrinsics found; give the output of `rs-enumerate-devices -c` or a JSON of "
            "rs.intrinsics fields (width, height, ppx, ppy, fx, fy)"
        )
    if depth_scale is None and name and "D405" in name:
        depth_scale, scale_note = D405_DEPTH_SCALE, f"D405 default depth units {D405_DEPTH_SCALE:g} m"
    p = _pick_profile(profiles, stream, width, height, path)
    notes = "; ".join(n for n in (name, scale_note) if n)  # "Intel RealSense D405; D405 default ..."
    source = f"realsense {path.name} {p.stream} {p.width}x{p.height}" + (f" ({notes})" if notes else "")
    return CameraIntrinsics(pinhole(p.fx, p.fy, p.ppx, p.ppy), p.height, p.width, source, depth_scale)


# --- resolution ----------------------------------------------------------------------------------------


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
    if not _same_aspect(intr.width, intr.height, width, height):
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
    _check_depth_scale(depth_scale, "depth_scale")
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
