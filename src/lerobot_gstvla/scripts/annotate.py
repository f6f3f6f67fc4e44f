"""``gstvla-annotate``: write DA-CoT targets (and, where missing, metric depth and K) into a LeRobotDataset.

    gstvla-annotate --dataset.repo_id=local/fetch --dataset.root=DIR --output_root=DIR2 \\
        [--locator=segmentation|detector] [--detector.name=google/owlv2-base-patch16-ensemble] \\
        [--depth.name=depth-anything/Depth-Anything-V2-Metric-Indoor-Large-hf] [--camera=front] \\
        [--intrinsics.fovy=43.3 | --intrinsics.matrix='[[fx,0,cx],[0,fy,cy],[0,0,1]]'] [--in_place=true]

Every frame of the output holds the input's features plus ``observation.dacot`` (33,) float32 and
``observation.dacot_valid`` (33,) bool (layout: ``dacot/schema.py``), and, when the input lacks them,
``observation.depth.<camera>`` (a depth-map image feature in metres, from the frozen depth expert) and
``observation.intrinsics.<camera>`` (3, 3). The output is built in ``.<name>.partial`` next to the output
root and renamed at the end, so the input is never touched and a killed run leaves no half dataset;
rerunning the same command resumes from the last finished episode. ``--in_place=true`` writes over the
input root and keeps the original as ``<root>.bak``.
"""

import json
import logging
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from lerobot.configs import parser
from tqdm import tqdm

from lerobot_gstvla.dacot.annotate import AnnotatorConfig, Episode, annotate_episode
from lerobot_gstvla.dacot.locators import (
    DetectorLocator,
    SegmentationLocator,
    backproject_depth,
    box_centre_point,
    parse_instruction,
)
from lerobot_gstvla.dacot.schema import DACOT_DIM, FIELDS, THOUGHTS
from lerobot_gstvla.scripts.durable import commit_episode
from lerobot_gstvla.scripts.interrupt import StopRequest

PROGRESS_FILE = "meta/gstvla_annotate.json"
DEFAULT_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
OBS_DACOT, OBS_DACOT_VALID = "observation.dacot", "observation.dacot_valid"
THOUGHT_COLUMNS = {
    th: np.concatenate([np.arange(f.start, f.start + f.size) for f in FIELDS if f.thought == th])
    for th in THOUGHTS
}  # entries of the DA-CoT vector per thought


@dataclass
class InputDatasetConfig:
    repo_id: str = "local/gstvla_fetch"  # id of the dataset to annotate (with root: any local id)
    root: str | None = None  # its directory; None = $HF_LEROBOT_HOME/<repo_id> (or the Hub cache)


@dataclass
class DepthConfig:
    name: str | None = (
        None  # metric depth model (Hub id or folder) for datasets without depth; None = required in data
    )
    input_size: int = 518  # shorter image side fed to it (Depth Anything V2: 518)
    batch_size: int = 8  # frames per forward pass
    device: str = "cpu"


@dataclass
class IntrinsicsConfig:
    fovy: float | None = None  # vertical field of view (deg) of the camera, square pixels, centred
    matrix: list[list[float]] | None = None  # or K itself, in pixels of the stored image


@dataclass
class DetectorConfig:
    name: str = "google/owlv2-base-patch16-ensemble"  # open-vocabulary detector (Hub id or folder)
    threshold: float = 0.1  # minimum box score; below it the object counts as not found
    ring_fraction: float = 0.05  # support-plane ring around the box, fraction of the shorter image side
    min_height_m: float = 0.01  # box pixels at least this far above the support plane are the object
    device: str = "cpu"


@dataclass
class SegmentationConfig:
    key: str | None = None  # instance segmentation key; None = sim.segmentation.<camera>
    labels: list[str] | None = None  # names of ids 1..n; None = the Fetch task table, by the instruction


@dataclass
class DemoConfig:
    ee_key: str = "sim.ee_pose"  # end-effector pose per frame: [x, y, z, qw, qx, qy, qz]
    ee_frame: str = "world"  # "world" (mapped with extrinsics_key) or "camera"
    extrinsics_key: str | None = None  # world_from_camera (4, 4); None = sim.camera_extrinsics.<camera>
    gripper_key: str | None = (
        "sim.gripper_open"  # gripper opening (larger = more open); None = no gripper events
    )
    gripper_index: int = 0  # entry of that feature
    place_key: str | None = "sim.goal"  # world place target (3,) used with --locator=segmentation


@dataclass
class AnnotateConfig:
    dataset: InputDatasetConfig = field(default_factory=InputDatasetConfig)
    output_root: str | None = None  # new dataset directory (must not exist); required unless in_place
    output_repo_id: str | None = None  # id written into the output; None = the input's
    in_place: bool = False  # replace the input root, keeping it as <root>.bak
    camera: str = "front"  # the camera whose depth, K and masks are used
    locator: str = "segmentation"  # "segmentation" (simulator masks) or "detector" (open-vocabulary)
    segmentation: SegmentationConfig = field(default_factory=SegmentationConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    intrinsics: IntrinsicsConfig = field(default_factory=IntrinsicsConfig)
    demo: DemoConfig = field(default_factory=DemoConfig)
    annotator: AnnotatorConfig = field(default_factory=AnnotatorConfig)


# ---- what the output holds ----------------------------------------------------------------------------


def output_features(meta, cfg: AnnotateConfig) -> tuple[dict, bool, bool]:
    """Feature spec of the output, and whether depth / K are added for the camera."""
    cam = cfg.camera
    depth_key, k_key = f"observation.depth.{cam}", f"observation.intrinsics.{cam}"
    image_key = f"observation.images.{cam}"
    if image_key not in meta.features:
        raise KeyError(f"--camera={cam}: {image_key} is not in the dataset; cameras: {meta.camera_keys}")
    feats = {}
    for name, ft in meta.features.items():
        if name in DEFAULT_FEATURES or name in (OBS_DACOT, OBS_DACOT_VALID):
            continue
        spec = {"dtype": ft["dtype"], "shape": tuple(ft["shape"]), "names": ft.get("names")}
        if name in meta.depth_keys:
            spec["info"] = {"is_depth_map": True}
        feats[name] = spec
    h, w = (
        feats[image_key]["shape"][:2] if feats[image_key]["shape"][-1] == 3 else feats[image_key]["shape"][1:]
    )
    add_depth = depth_key not in feats
    if add_depth and not cfg.depth.name:
        raise ValueError(
            f"the dataset has no {depth_key}: give a metric depth model with --depth.name=<Hub id or "
            "folder> (e.g. depth-anything/Depth-Anything-V2-Metric-Indoor-Large-hf)"
        )
    if not add_depth and cfg.depth.name:
        raise ValueError(f"the dataset already has {depth_key}; drop --depth.name={cfg.depth.name}")
    if add_depth:
        feats[depth_key] = {
            "dtype": "image",
            "shape": (h, w, 1),
            "names": ["height", "width", "channels"],
            "info": {"is_depth_map": True},
        }
    add_k = k_key not in feats
    given = cfg.intrinsics.fovy is not None or cfg.intrinsics.matrix is not None
    if add_k and not given:
        raise ValueError(
            f"the dataset has no {k_key}: give --intrinsics.fovy=<deg> or "
            "--intrinsics.matrix='[[fx,0,cx],[0,fy,cy],[0,0,1]]' (pixels of the stored image)"
        )
    if not add_k and given:
        raise ValueError(f"the dataset already has {k_key}; drop --intrinsics.*")
    if add_k:
        feats[k_key] = {"dtype": "float32", "shape": (3, 3), "names": None}
    feats[OBS_DACOT] = {"dtype": "float32", "shape": (DACOT_DIM,), "names": None}
    feats[OBS_DACOT_VALID] = {"dtype": "bool", "shape": (DACOT_DIM,), "names": None}
    return feats, add_depth, add_k


def constant_intrinsics(cfg: IntrinsicsConfig, height: int, width: int) -> np.ndarray:
    if cfg.matrix is not None and cfg.fovy is not None:
        raise ValueError("give either --intrinsics.fovy or --intrinsics.matrix, not both")
    if cfg.matrix is not None:
        K = np.asarray(cfg.matrix, np.float32)
        if K.shape != (3, 3):
            raise ValueError(f"--intrinsics.matrix must be 3 x 3, got shape {K.shape}")
        return K
    f = 0.5 * height / np.tan(np.deg2rad(cfg.fovy) / 2)
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], np.float32)


def to_output(frame: dict, feats: dict) -> dict:
    """A dataset item (tensors, CHW images in [0, 1], depth (1, H, W) metres) -> an add_frame dict."""
    out = {"task": frame["task"]}
    for name, spec in feats.items():
        value = frame[name]
        if spec["dtype"] in ("image", "video"):
            arr = value.numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
            if spec.get("info", {}).get("is_depth_map"):
                out[name] = arr.reshape(spec["shape"]).astype(np.float32)  # (H, W, 1) metres, lossless TIFF
            else:
                out[name] = np.round(np.clip(arr.transpose(1, 2, 0), 0, 1) * 255).astype(
                    np.uint8
                )  # (H, W, 3)
        elif spec["dtype"] == "string":
            out[name] = str(value)
        else:
            arr = value.numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
            out[name] = arr.astype(spec["dtype"]).reshape(spec["shape"])
    return out


# ---- one episode ----------------------------------------------------------------------------------------


class EpisodeBuilder:
    """Dataset frames of one episode -> :class:`Episode` (plus added depth and K written into the frames)."""

    def __init__(self, cfg: AnnotateConfig, meta, add_depth: bool, add_k: bool):
        self.cfg, self.meta, self.fps = cfg, meta, meta.fps
        cam = cfg.camera
        self.image_key, self.depth_key, self.k_key = (
            f"observation.images.{cam}",
            f"observation.depth.{cam}",
            f"observation.intrinsics.{cam}",
        )
        self.seg_key = cfg.segmentation.key or f"sim.segmentation.{cam}"
        self.ext_key = cfg.demo.extrinsics_key or f"sim.camera_extrinsics.{cam}"
        self.expert = None
        if add_depth:
            from lerobot_gstvla.model.config import EncoderConfig
            from lerobot_gstvla.model.encoders import build_depth_expert

            enc = EncoderConfig(
                depth_source="expert", depth_name=cfg.depth.name, depth_input_size=cfg.depth.input_size
            )
            self.expert = build_depth_expert(enc).to(cfg.depth.device)
        shape = meta.features[self.image_key]["shape"]
        self.K = constant_intrinsics(cfg.intrinsics, shape[0], shape[1]) if add_k else None
        self.locator, self.warnings = self._locator(), []
        self.tick = lambda stage: None  # progress of the slow per-frame steps (set by the run to the bar)

    def _locator(self):
        cfg, feats = self.cfg, self.meta.features
        if cfg.locator == "segmentation":
            if self.seg_key not in feats:
                logging.warning(
                    "no %s in the dataset and no detector (--locator=detector): c1, c2 and c3 are marked "
                    "invalid on every frame; only c4 (waypoints) is annotated",
                    self.seg_key,
                )
                return None
            return SegmentationLocator(cfg.segmentation.labels)
        if cfg.locator == "detector":
            d = cfg.detector
            return DetectorLocator(d.name, d.threshold, d.ring_fraction, d.min_height_m, d.device)
        raise ValueError(f"--locator={cfg.locator!r}: expected 'segmentation' or 'detector'")

    def add_depth_and_k(self, frames: list[dict]) -> None:
        if self.expert is not None:
            bs = self.cfg.depth.batch_size
            for i in range(0, len(frames), bs):
                rgb = (
                    torch.stack([f[self.image_key] for f in frames[i : i + bs]])
                    .float()
                    .to(self.cfg.depth.device)
                )
                depth = self.expert(rgb).cpu()  # (b, 1, H, W) metres
                for f, d in zip(frames[i : i + bs], depth, strict=True):
                    f[self.depth_key] = d
                self.tick(f"depth {min(i + bs, len(frames))}/{len(frames)}")
        if self.K is not None:
            for f in frames:
                f[self.k_key] = torch.from_numpy(self.K)

    def episode(self, frames: list[dict]) -> Episode:
        depth = np.stack([f[self.depth_key][0].numpy() for f in frames]).astype(np.float64)  # (T, H, W) m
        K = np.stack([f[self.k_key].numpy() for f in frames]).astype(np.float64)  # (T, 3, 3)
        instruction = frames[0]["task"]
        target, place_phrase = parse_instruction(instruction)
        masks, place, target_is_place = [None] * len(frames), None, False
        if self.locator is not None and target is not None:
            if isinstance(self.locator, SegmentationLocator):
                masks = [self.locator.mask(f[self.seg_key].numpy(), target, instruction) for f in frames]
                place = self._world_points(frames, self.cfg.demo.place_key)
                # "move the gripper to the purple target": no segmented object, the place is the target
                target_is_place = (
                    self.locator.object_index(target, instruction) is None and place_phrase is not None
                )
            else:
                masks, place = self._detect(frames, depth, K, target, place_phrase)
        ee_pos, ee_rot = self._ee(frames)
        gripper = None
        if self.cfg.demo.gripper_key and self.cfg.demo.gripper_key in frames[0]:
            gripper = np.array(
                [
                    np.asarray(f[self.cfg.demo.gripper_key]).reshape(-1)[self.cfg.demo.gripper_index]
                    for f in frames
                ],
                np.float64,
            )
        return Episode(depth, K, masks, self.fps, ee_pos, ee_rot, gripper, place, target_is_place)

    def _detect(self, frames, depth, K, target, place_phrase):
        masks, place = [], np.full((len(frames), 3), np.nan)
        phrases = [target] + ([place_phrase] if place_phrase else [])
        for t, f in enumerate(frames):
            rgb = np.round(f[self.image_key].numpy().transpose(1, 2, 0) * 255).astype(np.uint8)  # (H, W, 3)
            points, ok = backproject_depth(depth[t], K[t])
            found = self.locator.detect(rgb, phrases)
            masks.append(None if found[0] is None else self.locator.box_mask(found[0][0], points, ok))
            if len(found) > 1 and found[1] is not None:
                place[t] = box_centre_point(found[1][0], points, ok)
            self.tick(f"detecting {t + 1}/{len(frames)}")
        return masks, place

    def _world_from_camera(self, frames) -> np.ndarray | None:
        if self.ext_key not in frames[0]:
            return None
        return np.stack([f[self.ext_key].numpy() for f in frames]).astype(np.float64)  # (T, 4, 4)

    def _world_points(self, frames, key: str | None) -> np.ndarray | None:
        T = self._world_from_camera(frames)
        if not key or key not in frames[0] or T is None:
            self._warn(f"no {key} with {self.ext_key} in the dataset: object_to_target (c3) is invalid")
            return None
        p = np.stack([f[key].numpy() for f in frames]).astype(np.float64)  # (T, 3) world
        return np.einsum("tji,tj->ti", T[:, :3, :3], p - T[:, :3, 3])  # R^T (p - t)

    def _ee(self, frames):
        from lerobot_gstvla.envs.camera import quat_to_mat

        key = self.cfg.demo.ee_key
        if key not in frames[0]:
            self._warn(
                f"no {key} in the dataset: c2 and c4 (need the demonstration's end-effector) are invalid"
            )
            return None, None
        pose = np.stack([np.asarray(f[key]).reshape(-1) for f in frames]).astype(np.float64)
        if pose.shape[1] != 7:
            raise ValueError(
                f"--demo.ee_key={key} must hold [x, y, z, qw, qx, qy, qz], got {pose.shape[1]} values"
            )
        rot = np.stack([quat_to_mat(q) for q in pose[:, 3:]])
        if self.cfg.demo.ee_frame == "camera":
            return pose[:, :3], rot
        if self.cfg.demo.ee_frame != "world":
            raise ValueError(f"--demo.ee_frame={self.cfg.demo.ee_frame!r}: expected 'world' or 'camera'")
        T = self._world_from_camera(frames)
        if T is None:
            raise KeyError(
                f"--demo.ee_frame=world needs the camera pose {self.ext_key} (world_from_camera, 4 x 4); "
                "set --demo.extrinsics_key or --demo.ee_frame=camera"
            )
        R = T[:, :3, :3]
        return np.einsum("tji,tj->ti", R, pose[:, :3] - T[:, :3, 3]), np.einsum("tji,tjk->tik", R, rot)

    def _warn(self, message: str) -> None:
        if message not in self.warnings:
            self.warnings.append(message)
            logging.warning(message)


# ---- the run ----------------------------------------------------------------------------------------------


def _settings(cfg: AnnotateConfig) -> dict:
    s = asdict(cfg)
    s.pop("in_place")
    return s


def _save_progress(root: Path, progress: dict) -> None:
    path = root / PROGRESS_FILE
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(progress, indent=2))
    os.replace(tmp, path)


def _paths(cfg: AnnotateConfig, input_root: Path) -> tuple[Path, Path, Path | None]:
    """(output root, partial build dir, backup dir or None)."""
    if cfg.in_place:
        if cfg.output_root:
            raise ValueError("--in_place=true writes over --dataset.root; drop --output_root")
        out = input_root
    elif not cfg.output_root:
        raise ValueError(
            "give --output_root=<new dir> (or --in_place=true to replace the input, keeping a backup)"
        )
    else:
        out = Path(cfg.output_root).resolve()
        if out == input_root:
            raise ValueError("--output_root equals --dataset.root; use --in_place=true to annotate in place")
    partial = out.parent / f".{out.name}.partial"
    backup = out.with_name(out.name + ".bak") if cfg.in_place else None
    return out, partial, backup


def _open_partial(cfg, partial: Path, feats: dict, meta, repo_id: str):
    """Create the partial output or resume it; returns (dataset, progress)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    progress_path = partial / PROGRESS_FILE
    if progress_path.exists():
        progress = json.loads(progress_path.read_text())
        if progress["settings"] != _settings(cfg):
            raise ValueError(
                f"{partial} holds a run with other settings; delete it or rerun with {progress['settings']}"
            )
        try:
            ds = LeRobotDataset.resume(repo_id, root=partial)
            done = progress["episodes_done"] + (ds.meta.total_episodes == progress["episodes_done"] + 1)
            if ds.meta.total_episodes == done:
                progress.update(episodes_done=done, pending=None)
                return ds, progress
        except Exception as err:  # a hard kill mid-write: the partial build cannot be trusted
            logging.warning("cannot resume %s (%s)", partial, err)
        logging.warning("the partial build %s is inconsistent; starting over", partial)
    if partial.exists():
        shutil.rmtree(partial)
    use_videos = any(f["dtype"] == "video" for f in feats.values())
    ds = LeRobotDataset.create(
        repo_id, meta.fps, feats, root=partial, robot_type=meta.robot_type, use_videos=use_videos
    )
    progress = {"settings": _settings(cfg), "episodes_done": 0, "pending": None, "complete": False}
    _save_progress(partial, progress)
    return ds, progress


def _finish(partial: Path, out: Path, backup: Path | None) -> None:
    if backup is not None and out.exists():
        os.rename(out, backup)
    os.rename(partial, out)


def check_input(root: Path, repo_id: str, given_root: bool) -> None:
    """Before anything is created: the input must be a local LeRobot dataset, of the id given when its
    recorder wrote one down. gstvla-annotate never downloads (download with ``hf download --repo-type
    dataset <id> --local-dir <dir>`` first)."""
    where = f"--dataset.root={root}" if given_root else f"{root} (HF_LEROBOT_HOME/--dataset.repo_id)"
    if not (root / "meta" / "info.json").is_file():
        what = "does not exist" if not root.exists() else "is not a LeRobot dataset (no meta/info.json)"
        raise FileNotFoundError(
            f"{where} {what}; give the root of a local dataset (gstvla-annotate does not "
            f"download: fetch a Hub dataset first, e.g. hf download --repo-type dataset "
            f"{repo_id} --local-dir DIR)"
        )
    record = root / "meta" / "gstvla_record.json"
    if record.is_file():
        recorded = json.loads(record.read_text()).get("repo_id")
        if recorded is not None and recorded != repo_id:
            raise ValueError(
                f"--dataset.repo_id={repo_id} but {root} was recorded as {recorded}; pass "
                f"--dataset.repo_id={recorded} (the output is stamped with it)"
            )


@parser.wrap()
def annotate(cfg: AnnotateConfig) -> Path:
    """Annotate every episode; returns the output root."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.constants import HF_LEROBOT_HOME

    input_root = (
        Path(cfg.dataset.root).resolve() if cfg.dataset.root else HF_LEROBOT_HOME / cfg.dataset.repo_id
    )
    check_input(input_root, cfg.dataset.repo_id, given_root=cfg.dataset.root is not None)
    out, partial, backup = _paths(cfg, input_root)
    progress_path = partial / PROGRESS_FILE
    if progress_path.exists() and json.loads(progress_path.read_text()).get("complete"):
        _finish(partial, out, backup)  # killed between the renames of a finished run
        logging.info("finished the rename of a completed run into %s", out)
        return out
    if backup is not None and backup.exists():
        raise FileExistsError(f"{backup} exists: move it away before annotating {input_root} in place")
    if not cfg.in_place and out.exists():
        raise FileExistsError(f"--output_root={out} exists; choose a new directory")
    src = LeRobotDataset(cfg.dataset.repo_id, root=input_root, depth_output_unit="m")
    feats, add_depth, add_k = output_features(src.meta, cfg)
    builder = EpisodeBuilder(cfg, src.meta, add_depth, add_k)
    repo_id = cfg.output_repo_id or cfg.dataset.repo_id
    dst, progress = _open_partial(cfg, partial, feats, src.meta, repo_id)
    lengths = [int(n) for n in src.meta.episodes["length"]]
    starts = np.concatenate([[0], np.cumsum(lengths)])
    done = progress["episodes_done"]
    bar = tqdm(total=int(starts[-1]), initial=int(starts[done]), desc="gstvla-annotate", unit="frame")
    counts = dict.fromkeys(THOUGHTS, 0)
    timing = {"read": 0.0, "depth": 0.0, "locate": 0.0, "annotate": 0.0, "write": 0.0}
    builder.tick = lambda stage: bar.set_postfix_str(f"episode {ep}: {stage}")
    n_frames, stopped = 0, False
    with StopRequest() as stop:
        try:
            for ep in range(done, len(lengths)):
                if stop.requested:
                    stopped = True
                    break
                t0 = time.perf_counter()
                frames = [src[int(i)] for i in range(starts[ep], starts[ep + 1])]
                t1 = time.perf_counter()
                builder.add_depth_and_k(frames)
                t2 = time.perf_counter()
                episode = builder.episode(frames)
                t3 = time.perf_counter()
                result = annotate_episode(episode, cfg.annotator)
                t4 = time.perf_counter()
                for f, vec, ok in zip(frames, result.vector, result.valid, strict=True):
                    f[OBS_DACOT], f[OBS_DACOT_VALID] = torch.from_numpy(vec), torch.from_numpy(ok)
                    dst.add_frame(to_output(f, feats))
                progress["pending"] = ep
                _save_progress(partial, progress)
                dst = commit_episode(dst)
                progress.update(episodes_done=ep + 1, pending=None)
                _save_progress(partial, progress)
                for th, cols in THOUGHT_COLUMNS.items():
                    counts[th] += int(result.valid[:, cols].all(1).sum())
                for k, dt in zip(
                    timing, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, time.perf_counter() - t4), strict=True
                ):
                    timing[k] += dt
                n_frames += len(frames)
                bar.update(len(frames))
                bar.set_postfix(s_per_frame=f"{sum(timing.values()) / n_frames:.3f}")
        finally:
            bar.close()
            if dst.has_pending_frames():
                dst.clear_episode_buffer()
            dst.finalize()
    if n_frames:
        per = {k: v / n_frames for k, v in timing.items()}
        parts = ", ".join(f"{k} {v:.3f}" for k, v in per.items())
        print(
            f"gstvla-annotate: {n_frames} frames, {sum(per.values()):.3f} s/frame ({parts}); frames with each "
            f"thought valid: " + ", ".join(f"{k} {v}/{n_frames}" for k, v in counts.items()),
            flush=True,
        )
        for thought in ("c1", "c2", "c3", "c4"):
            if counts[thought] == 0:
                logging.warning("no frame got a valid %s in this run", thought)
    if stopped:
        logging.warning(
            "stopped by signal after %d/%d episodes; %s is untouched; rerun the same command to resume",
            progress["episodes_done"],
            len(lengths),
            input_root,
        )
        raise SystemExit(130)
    progress["complete"] = True
    _save_progress(partial, progress)
    _finish(partial, out, backup)
    logging.info("annotated dataset written to %s%s", out, f" (original kept in {backup})" if backup else "")
    return out


def main():
    from lerobot.utils.utils import init_logging

    init_logging()
    annotate()


if __name__ == "__main__":
    sys.exit(main())
