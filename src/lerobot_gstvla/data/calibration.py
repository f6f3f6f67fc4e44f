"""K from a camera's calibration files: an OpenCV calibration (:func:`from_opencv`), a ROS
``sensor_msgs/CameraInfo`` YAML (:func:`from_ros_camera_info`) and a RealSense dump (``rs-enumerate-devices
-c`` text or a JSON of the SDK's ``rs.intrinsics``, :func:`from_realsense`).

Each returns a :class:`~lerobot_gstvla.data.intrinsics.CameraIntrinsics` at the resolution it was calibrated
for, in the conventions of :mod:`lerobot_gstvla.data.intrinsics`; distortion coefficients are never part of K
(a warning names them when they are large).
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_gstvla.data.intrinsics import (
    D405_DEPTH_SCALE,
    CameraIntrinsics,
    pinhole,
    same_aspect,
)

logger = logging.getLogger(__name__)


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
        (p for p in of_stream if same_aspect(p.width, p.height, width, height)),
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
