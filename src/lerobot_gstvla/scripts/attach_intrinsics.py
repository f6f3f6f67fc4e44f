"""``gstvla-intrinsics``: attach pinhole intrinsics K (and the depth scale) of a camera to a LeRobotDataset.

    gstvla-intrinsics --dataset.root=DIR --camera=front --fov=69.4 [--fov_axis=vertical]
    gstvla-intrinsics --dataset.root=DIR --camera=front --opencv=calib.yaml
    gstvla-intrinsics --dataset.root=DIR --camera=front --ros=camera_info.yaml
    gstvla-intrinsics --dataset.root=DIR --camera=front --realsense=rs.txt [--stream=Color] \\
        [--depth_scale=0.001]

LeRobot 0.7.1's recorder stores no intrinsics; this writes K, in pixels of the images as stored (a K of
another resolution with the same aspect ratio is rescaled), into ``meta/info.json`` under
``features["observation.images.<camera>"]["info"]["camera.intrinsics"]``, with
``camera.intrinsics_source`` saying where it came from, and the depth scale (metres per raw depth unit)
on ``observation.images.<camera>_depth`` when the dataset has it and the source or ``--depth_scale``
gives one. Give exactly one source of K. The formats and conventions: :mod:`lerobot_gstvla.data.intrinsics` and :mod:`lerobot_gstvla.data.calibration`.

GST-VLA reads the depth at the colour pixel, so depth must be aligned to the colour image. When the
dataset has ``observation.images.<camera>_depth``, a few frames spread over the episodes are checked
first (:mod:`lerobot_gstvla.data.alignment`: do the depth edges lie on the colour edges, and at which
shift?): one line gives the verdict and the scores; "misaligned" is a ValueError and nothing is
written (LeRobot 0.7.1's RealSense class records depth unaligned: align it in the capture with
``rs.align(rs.stream.color)`` and re-record); "undetermined" is a warning. ``--check_alignment=false``
skips the check.
"""

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from lerobot.configs import parser

from lerobot_gstvla.keys import DEPTH_SUFFIX, INFO_DEPTH_SCALE
from lerobot_gstvla.scripts.cli_args import LocalDatasetArg

SOURCES = ("fov", "opencv", "ros", "realsense")
ALIGNMENT_FRAMES = 8  # frames read for the alignment check, spread over the episodes

logger = logging.getLogger(__name__)


@dataclass
class IntrinsicsConfig:
    dataset: LocalDatasetArg = field(default_factory=LocalDatasetArg)
    camera: str = "front"  # the camera: its images are observation.images.<camera>
    fov: float | None = None  # field of view in degrees (ideal pinhole, principal point at the centre)
    fov_axis: str = "vertical"  # the axis of --fov: vertical | horizontal | diagonal
    opencv: str | None = None  # an OpenCV calibration file (cv2.FileStorage YAML or XML, camera_matrix)
    ros: str | None = None  # a ROS sensor_msgs/CameraInfo YAML (camera_calibration file or echoed message)
    realsense: str | None = None  # the output of rs-enumerate-devices -c, or a JSON of rs.intrinsics fields
    stream: str = "Color"  # the RealSense stream of the camera's images (Color, Infrared 1, Depth)
    depth_scale: float | None = None  # metres per raw depth unit (D435 / D455: 0.001, D405: 0.0001)
    # check that <camera>_depth is aligned to the colour image (depth edges on colour edges) before
    # writing; false skips it: when the scene has no depth edges with colour contrast at them (a flat
    # table, objects of the table's colour) or the depth is known to be aligned
    check_alignment: bool = True

    def validate(self) -> None:
        given = [name for name in SOURCES if getattr(self, name) is not None]
        flags = ", ".join(f"--{name}" for name in SOURCES)
        if not given:
            raise ValueError(f"give one source of K: one of {flags} (e.g. --fov=69.4 or --opencv=calib.yaml)")
        if len(given) > 1:
            raise ValueError(
                f"give one source of K, not {len(given)}: {', '.join('--' + g for g in given)} were given"
            )
        if self.depth_scale is not None and not self.depth_scale > 0:
            raise ValueError(f"--depth_scale={self.depth_scale} must be > 0 metres per raw depth unit")

    def dataset_root(self) -> Path:
        if self.dataset.root is not None:
            return Path(self.dataset.root)
        from lerobot.utils.constants import HF_LEROBOT_HOME

        return HF_LEROBOT_HOME / self.dataset.repo_id


def read_source(cfg: IntrinsicsConfig, height: int, width: int):
    """The CameraIntrinsics of the source given; ``height`` x ``width`` is the stored images' size."""
    from lerobot_gstvla.data import calibration, intrinsics

    if cfg.fov is not None:
        return intrinsics.from_fov(cfg.fov, height, width, cfg.fov_axis)
    if cfg.opencv is not None:
        return calibration.from_opencv(cfg.opencv)
    if cfg.ros is not None:
        return calibration.from_ros_camera_info(cfg.ros)
    return calibration.from_realsense(cfg.realsense, cfg.stream, width=width, height=height)


def _sample_indices(episode_ranges: list[tuple[int, int]], n: int) -> list[int]:
    """Up to ``n`` frame indices spread over the episodes [from, to): evenly spaced episodes, and in each
    evenly spaced frames (the centres of equal parts)."""
    ranges = [(a, b) for a, b in episode_ranges if b > a]
    if not ranges:
        return []
    picks = np.linspace(0, len(ranges) - 1, min(n, len(ranges))).round().astype(int)
    per = max(1, n // len(picks))
    out = set()
    for e in picks:
        a, b = ranges[int(e)]
        m = min(per, b - a)
        out.update(a + int((k + 0.5) * (b - a) / m) for k in range(m))
    return sorted(out)


def read_alignment_frames(cfg: IntrinsicsConfig, root: Path, n: int = ALIGNMENT_FRAMES):
    """(rgb float (H, W, 3) in [0, 1], depth metres (H, W), 0 = invalid) of up to ``n`` frames of
    ``cfg.camera`` spread over the dataset's episodes, read by LeRobot (``depth_output_unit="m"``)."""
    import cv2
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_gstvla.data.depth import metric_depth
    from lerobot_gstvla.data.intrinsics import IMAGES_PREFIX

    ds = LeRobotDataset(cfg.dataset.repo_id, root=root, depth_output_unit="m")
    eps = ds.meta.episodes
    ranges = [
        (int(a), int(b)) for a, b in zip(eps["dataset_from_index"], eps["dataset_to_index"], strict=True)
    ]
    rgb_key = IMAGES_PREFIX + cfg.camera
    frames = []
    for i in _sample_indices(ranges, n):
        item = ds[i]
        rgb = item[rgb_key].permute(1, 2, 0).numpy().astype(np.float32)
        depth = metric_depth(item[rgb_key + DEPTH_SUFFIX][0].numpy().astype(np.float32))
        if depth.shape != rgb.shape[:2]:  # another resolution: compare at the colour image's pixels
            depth = cv2.resize(depth, (rgb.shape[1], rgb.shape[0]), interpolation=cv2.INTER_NEAREST)
        frames.append((np.clip(rgb, 0.0, 1.0), depth))
    return frames


def check_alignment(cfg: IntrinsicsConfig, root: Path):
    """The :class:`~lerobot_gstvla.data.alignment.AlignmentReport` of ``cfg.camera``'s depth against its
    colour image; prints it in one line, warns on "undetermined", ValueError on "misaligned"."""
    from lerobot_gstvla.data.alignment import edge_agreement
    from lerobot_gstvla.data.intrinsics import IMAGES_PREFIX

    report = edge_agreement(read_alignment_frames(cfg, root))
    print(f"{cfg.camera}{DEPTH_SUFFIX} alignment to {cfg.camera}: {report.summary()}")
    dy, dx = report.best_shift
    if report.verdict == "misaligned":
        raise ValueError(
            f"camera {cfg.camera!r}: its depth {IMAGES_PREFIX}{cfg.camera}{DEPTH_SUFFIX} is not aligned "
            f"to the colour image: the depth edges lie on the colour edges at a shift of (dy, dx) = "
            f"({dy}, {dx}) px (score {report.best_score:.2f}) and not at (0, 0) (score "
            f"{report.score_at_zero:.2f}). GST-VLA reads the depth at the colour pixel. Fix: align the depth "
            "to the colour stream in the capture, rs.align(rs.stream.color) on each frameset (LeRobot "
            "0.7.1's RealSense class does not), and re-record the dataset aligned. Nothing was written; "
            "--check_alignment=false skips this check"
        )
    if report.verdict == "undetermined":
        logger.warning(
            "%s%s: could not tell whether the depth is aligned to the colour image (%s); K is written. If "
            "the depth comes from LeRobot 0.7.1's RealSense class it is not aligned: align it with "
            "rs.align(rs.stream.color) in the capture and re-record",
            cfg.camera,
            DEPTH_SUFFIX,
            report.reason,
        )
    return report


def attach_intrinsics(cfg: IntrinsicsConfig) -> tuple[list[list[float]], str]:
    """Write K (and the depth scale) of ``cfg.camera`` into the dataset; returns (K, source) as written.

    With a depth feature and ``cfg.check_alignment``, :func:`check_alignment` runs first: a misaligned
    depth is a ValueError and nothing is written."""
    from lerobot_gstvla.data import intrinsics

    cfg.validate()
    root = cfg.dataset_root()
    H, W = intrinsics.stored_image_size(root, cfg.camera)
    intr = read_source(cfg, H, W)
    depth_key = f"{intrinsics.IMAGES_PREFIX}{cfg.camera}{DEPTH_SUFFIX}"
    if cfg.check_alignment and depth_key in intrinsics.read_info(root)["features"]:
        check_alignment(cfg, root)
    intrinsics.attach(root, cfg.camera, intr, cfg.depth_scale)
    info = intrinsics.read_info(root)
    K, source = intrinsics.read_attached(info["features"], cfg.camera)
    depth = info["features"].get(f"{intrinsics.IMAGES_PREFIX}{cfg.camera}{DEPTH_SUFFIX}") or {}
    scale = (depth.get("info") or {}).get(INFO_DEPTH_SCALE)
    rows = ", ".join("[" + ", ".join(f"{v:.6g}" for v in row) + "]" for row in K)
    depth_note = "" if scale is None else f"; depth_scale {scale:g} m per unit"
    print(f"{cfg.camera} ({W}x{H}): K = [{rows}] from {source}{depth_note}")
    return K, source


@parser.wrap()
def main_config(cfg: IntrinsicsConfig):
    return attach_intrinsics(cfg)


def main():
    from lerobot.utils.utils import init_logging

    init_logging()
    main_config()


if __name__ == "__main__":
    main()
