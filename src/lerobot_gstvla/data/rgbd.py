"""RGB-D scene folders -> LeRobot datasets for stage 1 (docs/design.md, "Depth-only scenes").

Stage 1 learns the Gaussian field with L_depth on RGB-D scenes next to L_flow on robot data. Scenes have
no robot, so they have no state and no action. Three steps, each a command:

1. ``gstvla-render-scenes`` writes MuJoCo table-top scenes (:mod:`lerobot_gstvla.envs.scenes`) in the
   ScanNet layout: the offline stand-in for a real RGB-D dataset.
2. ``gstvla-convert-rgbd`` reads a folder in one of the :data:`LAYOUTS` and writes a LeRobotDataset of RGB,
   metric z-depth and K (one episode per sequence, empty task, no state or action).
3. ``gstvla-mix-rgbd`` writes the stage-1 dataset: every frame of a robot dataset plus scene frames, a
   ``--scene_fraction`` of the whole. A scene frame has NaN state and action and ``frame.action_is_pad``
   true, so its action chunk is padding: the policy renders its depth (L_depth) and leaves it out of
   the reasoning and the action expert (L_flow is masked, never fed a made-up target). The dataset's
   statistics of the state and action are the robot dataset's.

LeRobot 0.7.1's ``lerobot-train`` reads one dataset (its MultiLeRobotDataset is deactivated), hence one
mixed dataset on disk rather than two sources sampled at train time.

Layouts (``depth_scale`` stored units per metre; ``depth_kind`` "z" for z-depth, "ray" for distance from
the camera centre, as Hypersim stores it):
- ``scannet``: ``<root>/<sequence>/color/<i>.jpg|png``, ``depth/<i>.png`` (16-bit), ``intrinsic/
  intrinsic_depth.txt`` (4 x 4 or 3 x 3, the K of the depth image). Colour images of another size are
  resized to the depth image (ScanNet's colour is 1296 x 968, its depth 640 x 480).
- ``paired``: ``<root>/<sequence>/rgb/<stem>.<ext>`` and ``depth/<stem>.png`` matched by file stem (NYU-
  style and Hypersim PNG exports); K per sequence in ``intrinsics.txt`` or per frame in
  ``intrinsics/<stem>.txt`` (3 x 3 or 4 x 4).
A folder that holds the layout's sub-folders directly is read as one sequence.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from lerobot_gstvla.keys import ACTION, FRAME_ACTION_IS_PAD, OBS_STATE, CameraKeys
from lerobot_gstvla.model.geometry import resize_intrinsics

LAYOUTS = ("scannet", "paired")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass(frozen=True)
class FrameFiles:
    color: Path
    depth: Path
    K: np.ndarray  # (3, 3) of the depth image


@dataclass(frozen=True)
class Sequence:
    name: str
    frames: list[FrameFiles]


# ---- writing the ScanNet layout (the rendered scenes) ---------------------------------------------------


def write_scannet_sequence(out: Path, name: str, frames, depth_scale: float = 1000.0) -> Path:
    """Write ``frames`` (:class:`~lerobot_gstvla.envs.scenes.SceneFrame`) as ScanNet's export does:
    JPEG colour, 16-bit depth in 1/``depth_scale`` m (0 = invalid), 4 x 4 K and camera-to-world poses."""
    from PIL import Image

    seq = Path(out) / name
    for sub in ("color", "depth", "intrinsic", "pose"):
        (seq / sub).mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(frames):
        Image.fromarray(f.rgb).save(seq / "color" / f"{i}.jpg", quality=95)
        mm = np.round(f.depth.astype(np.float64) * depth_scale)
        if mm.max() > np.iinfo(np.uint16).max:
            raise ValueError(
                f"{name} frame {i}: depth {f.depth.max():.2f} m overflows 16 bits at scale {depth_scale}"
            )
        Image.fromarray(mm.astype(np.uint16)).save(seq / "depth" / f"{i}.png")
        np.savetxt(seq / "pose" / f"{i}.txt", f.world_from_camera, fmt="%.6f")
    K4 = np.eye(4)
    K4[:3, :3] = frames[0].K
    for which in ("depth", "color"):
        np.savetxt(seq / "intrinsic" / f"intrinsic_{which}.txt", K4, fmt="%.6f")
    return seq


# ---- reading the layouts --------------------------------------------------------------------------------


def read_intrinsics(path: Path) -> np.ndarray:
    """K (3, 3) from a text file of a 3 x 3 or 4 x 4 matrix; anything else is an error naming the file."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: intrinsics file missing")
    try:
        m = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise ValueError(f"{path}: not a matrix of numbers ({e})") from e
    if m.shape not in ((3, 3), (4, 4)):
        raise ValueError(f"{path}: a {m.shape} matrix; expected 3 x 3 or 4 x 4 intrinsics")
    K = m[:3, :3]
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1])):
        raise ValueError(f"{path}: not a pinhole K (fx, fy > 0, last row 0 0 1): {K.tolist()}")
    return K


def _numeric_key(p: Path):
    return (0, int(p.stem), "") if p.stem.isdigit() else (1, 0, p.stem)


def _images(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=_numeric_key)


def _sequence_dirs(root: Path, marker: str) -> list[Path]:
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such folder")
    if (root / marker).is_dir():
        return [root]
    found = sorted(p for p in root.iterdir() if (p / marker).is_dir())
    if not found:
        raise FileNotFoundError(f"{root}: no sequence folder with a '{marker}/' sub-folder")
    return found


def read_layout(root: Path, layout: str, color_dir: str = "rgb", depth_dir: str = "depth") -> list[Sequence]:
    """The sequences of an RGB-D folder in ``layout``; a colour frame without its depth (or K) is an error
    naming the missing file."""
    if layout not in LAYOUTS:
        raise ValueError(f"--layout={layout!r}; choose one of {LAYOUTS}")
    if layout == "scannet":
        color_dir, depth_dir = "color", "depth"
    sequences = []
    for seq in _sequence_dirs(root, color_dir):
        if layout == "scannet":
            shared = read_intrinsics(seq / "intrinsic" / "intrinsic_depth.txt")
        else:
            shared = read_intrinsics(seq / "intrinsics.txt") if (seq / "intrinsics.txt").exists() else None
        frames = []
        for color in _images(seq / color_dir):
            depth = seq / depth_dir / f"{color.stem}.png"
            if not depth.is_file():
                raise FileNotFoundError(f"{depth}: the depth of {color} is missing")
            K = shared if shared is not None else read_intrinsics(seq / "intrinsics" / f"{color.stem}.txt")
            frames.append(FrameFiles(color, depth, K))
        if len(frames) < 2:
            raise ValueError(
                f"{seq / color_dir}: {len(frames)} colour image(s) ({', '.join(IMAGE_SUFFIXES)}); a sequence "
                "needs at least 2 frames (LeRobot's statistics of a 1-frame episode have other shapes)"
            )
        sequences.append(Sequence(seq.name, frames))
    return sequences


def ray_to_z(distance: np.ndarray, K: np.ndarray) -> np.ndarray:
    """z-depth of a map of distances from the camera centre: z = d / ||K^-1 [u, v, 1]|| (pixel centres)."""
    H, W = distance.shape
    v, u = np.mgrid[0:H, 0:W] + 0.5
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    return (distance / np.linalg.norm(rays, axis=-1)).astype(np.float32)


def load_frame(f: FrameFiles, depth_scale: float, depth_kind: str = "z") -> tuple[np.ndarray, np.ndarray]:
    """RGB (H, W, 3) uint8 at the depth image's size and metric z-depth (H, W) float32 (0 = invalid)."""
    from PIL import Image, UnidentifiedImageError

    def read(path: Path):
        try:
            image = Image.open(path)
            image.load()
            return image
        except (UnidentifiedImageError, OSError) as e:
            raise ValueError(f"cannot read {path}: {e}") from e

    raw, color = read(f.depth), read(f.color).convert("RGB")
    depth = np.asarray(raw)
    if depth.ndim != 2 or depth.dtype not in (np.uint16, np.int32):
        raise ValueError(
            f"{f.depth}: mode {raw.mode}, dtype {depth.dtype}; expected a single-channel 16-bit depth PNG"
        )
    depth = depth.astype(np.float32) / depth_scale
    if depth_kind == "ray":
        depth = np.where(depth > 0, ray_to_z(depth, f.K), 0.0).astype(np.float32)
    elif depth_kind != "z":
        raise ValueError(f"--depth_kind={depth_kind!r}; use 'z' or 'ray'")
    if color.size != (depth.shape[1], depth.shape[0]):
        color = color.resize((depth.shape[1], depth.shape[0]), Image.BILINEAR)
    return np.asarray(color), depth


def square_crop_resize(
    rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, size: int | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre-crop to a square and resize to ``size`` (None keeps the image): RGB bilinear (antialiased),
    depth ``nearest-exact`` (the preprocessor's rules), K shifted by the crop and rescaled."""
    if size is None:
        return rgb, depth, K
    H, W = depth.shape
    s = min(H, W)
    y0, x0 = (H - s) // 2, (W - s) // 2
    K = K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    img = torch.from_numpy(np.ascontiguousarray(rgb[y0 : y0 + s, x0 : x0 + s])).permute(2, 0, 1)[None].float()
    d = torch.from_numpy(np.ascontiguousarray(depth[y0 : y0 + s, x0 : x0 + s]))[None, None]
    if s != size:
        img = F.interpolate(img, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
        d = F.interpolate(d, size=(size, size), mode="nearest-exact")
        K = resize_intrinsics(torch.from_numpy(K), (s, s), (size, size)).numpy()
    rgb = img[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()
    return rgb, d[0, 0].numpy(), K


def scene_frames(
    seq: Sequence, camera: str, depth_scale: float, depth_kind: str, size: int | None
) -> Iterator[dict]:
    """``add_frame`` dicts of one sequence (empty task: a scene has no instruction)."""
    keys = CameraKeys(camera)
    for f in seq.frames:
        rgb, depth, K = square_crop_resize(*load_frame(f, depth_scale, depth_kind), f.K, size)
        yield {
            keys.image: rgb,
            keys.depth: depth[..., None].astype(np.float32),
            keys.intrinsics: K.astype(np.float32),
            "task": "",
        }


# ---- mixing with a robot dataset ------------------------------------------------------------------------


def mixed_features(robot_features: dict, camera: str) -> dict:
    """The stage-1 dataset's features: the robot camera's RGB / depth / K, state, action and the flag."""
    keys = CameraKeys(camera)
    needed = (keys.image, keys.depth, keys.intrinsics, OBS_STATE, ACTION)
    missing = [k for k in needed if k not in robot_features]
    if missing:
        raise KeyError(f"the robot dataset lacks {missing}: stage 1 needs RGB, depth, K, state and action")
    feats = {k: dict(robot_features[k]) for k in needed}
    feats[FRAME_ACTION_IS_PAD] = {"dtype": "bool", "shape": (1,), "names": None}
    return feats


def scene_count(robot_frames: int, scene_fraction: float) -> int:
    """Scene frames that make up ``scene_fraction`` of the mixed dataset: f / (1 - f) per robot frame."""
    if not 0.0 <= scene_fraction < 1.0:
        raise ValueError(f"--scene_fraction={scene_fraction} must be in [0, 1)")
    return round(robot_frames * scene_fraction / (1.0 - scene_fraction))


def write_new_dataset(
    root: Path, repo_id: str, fps: int, features: dict, episodes, video: bool, stats: dict | None = None
) -> Path:
    """Write ``episodes`` (an iterable of lists of ``add_frame`` dicts) as a new LeRobotDataset at
    ``root``, with ``stats`` (feature -> statistics) replacing LeRobot's aggregated ones for those features.
    It is built in ``.<name>.partial`` beside ``root`` and renamed when complete, so a killed run leaves
    no half dataset; an existing ``root`` is an error."""
    import shutil

    from lerobot.datasets.io_utils import load_stats, write_stats
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if root.exists():
        raise FileExistsError(f"{root} exists; choose a new --dataset.root")
    partial = root.with_name(f".{root.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    ds = LeRobotDataset.create(repo_id, fps, features, root=partial, use_videos=video)
    try:
        for frames in episodes:
            for frame in frames:
                ds.add_frame(frame)
            ds.save_episode()
    finally:
        ds.finalize()
    if stats:
        write_stats({**load_stats(partial), **stats}, partial)
    partial.rename(root)
    return root


def mix_robot_and_scenes(
    robot_ds, scene_ds, camera: str, scene_fraction: float, root: Path, repo_id: str
) -> tuple[Path, int, int]:
    """Write the stage-1 dataset (module docstring, step 3); returns its root and the robot and scene
    frame counts. Scene episodes (sequences) are taken whole and in order, cycling through ``scene_ds``
    when more are needed than it holds, until the scene frames reach ``scene_count``."""
    from tqdm import tqdm

    from lerobot_gstvla.data.writer import frame_from_item

    feats = mixed_features(robot_ds.meta.features, camera)
    keys = CameraKeys(camera)
    want, have = feats[keys.image]["shape"], scene_ds.meta.features.get(keys.image, {}).get("shape")
    if have is None or tuple(have) != tuple(want):
        raise ValueError(
            f"scene images {have} and robot images {want} ({keys.image}) differ: convert the scenes with "
            f"gstvla-convert-rgbd --camera={camera} --image_size={want[0]}"
        )
    camera_feats = {k: feats[k] for k in (keys.image, keys.depth, keys.intrinsics)}
    robot_feats = {**camera_feats, OBS_STATE: feats[OBS_STATE], ACTION: feats[ACTION]}
    n_robot, n_scene = len(robot_ds), scene_count(len(robot_ds), scene_fraction)
    if n_scene and len(scene_ds) == 0:
        raise ValueError("the scene dataset is empty")
    absent = {k: np.full(feats[k]["shape"], np.nan, np.float32) for k in (OBS_STATE, ACTION)}
    bar = tqdm(total=n_robot + n_scene, desc="gstvla-mix-rgbd", unit="frame")
    written = {"scene": 0}

    def episodes():
        ends = np.cumsum([int(n) for n in robot_ds.meta.episodes["length"]])
        starts = ends - np.asarray(robot_ds.meta.episodes["length"])
        for a, b in zip(starts, ends, strict=True):
            frames = []
            for i in range(int(a), int(b)):
                frame = frame_from_item(robot_ds[i], robot_feats)
                frame[FRAME_ACTION_IS_PAD] = np.array([False])
                frames.append(frame)
            bar.update(len(frames))
            yield frames
        # whole scene episodes, in order, cycling, until there are n_scene frames (the last one may
        # overshoot by less than an episode: LeRobot's statistics of a 1-frame episode have other shapes)
        scene_lengths = [int(n) for n in scene_ds.meta.episodes["length"]]
        scene_starts = np.cumsum([0, *scene_lengths[:-1]])
        taken, e = 0, 0
        while taken < n_scene:
            a, n = int(scene_starts[e % len(scene_lengths)]), scene_lengths[e % len(scene_lengths)]
            frames = [
                {
                    **frame_from_item(scene_ds[i], camera_feats),
                    **{k: v.copy() for k, v in absent.items()},
                    FRAME_ACTION_IS_PAD: np.array([True]),
                    "task": "",
                }
                for i in range(a, a + n)
            ]
            taken, e = taken + n, e + 1
            written["scene"] = taken
            bar.update(n)
            yield frames

    video = feats[keys.image]["dtype"] == "video"
    # The scene frames' NaN state and action would make the aggregated statistics NaN: the state and
    # action are normalised with the robot dataset's statistics.
    robot_stats = {
        k: {s: np.asarray(v) for s, v in robot_ds.meta.stats[k].items()} for k in (OBS_STATE, ACTION)
    }
    try:
        root = write_new_dataset(root, repo_id, robot_ds.meta.fps, feats, episodes(), video, robot_stats)
    finally:
        bar.close()
    return root, n_robot, written["scene"]
