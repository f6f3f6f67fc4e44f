"""Reading one demonstration of a LeRobotDataset for DA-CoT annotation (docs/annotation.md).

:class:`EpisodeBuilder` turns the dataset frames of an episode into the :class:`Episode` that
:func:`lerobot_gstvla.data.annotation.annotator.annotate_episode` annotates: depth (from the data, or the frozen
metric depth expert), K (from the data, or a constant one), the object masks of the instruction's target
(the simulator's segmentation, or an open-vocabulary detector), the place target, and the end-effector
trajectory in the camera frame. :class:`EpisodeSourceConfig` holds the settings, which ``gstvla-annotate``
takes as CLI flags (``--camera``, ``--locator``, ``--segmentation.*``, ``--detector.*``, ``--depth.*``,
``--intrinsics.*``, ``--demo.*``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import torch

from lerobot_gstvla.data.annotation.annotator import Episode
from lerobot_gstvla.data.annotation.locators import (
    DetectorLocator,
    SegmentationLocator,
    backproject_depth,
    box_centre_point,
    parse_instruction,
)
from lerobot_gstvla.data.annotation.state import StateEpisode
from lerobot_gstvla.data.depth import metric_depth
from lerobot_gstvla.keys import (
    INFO_INTRINSICS,
    SIM_EE_POSE,
    SIM_GOAL,
    SIM_GRIPPER_OPEN,
    SIM_OBJECT_POSES,
    SIM_TARGET_OBJECT,
    CameraKeys,
)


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
    # names of ids 1..n; None = those the dataset records per instruction (the segmentation feature's
    # info["labels"], written by gstvla-record)
    labels: list[str] | None = None


@dataclass
class TrajectoryKeysConfig:
    """Where the demonstration's end effector, gripper and place target are in the dataset (``--demo.*``)."""

    ee_key: str = SIM_EE_POSE  # end-effector pose per frame: [x, y, z, qw, qx, qy, qz]
    ee_frame: str = "world"  # "world" (mapped with extrinsics_key) or "camera"
    extrinsics_key: str | None = None  # world_from_camera (4, 4); None = sim.camera_extrinsics.<camera>
    gripper_key: str | None = SIM_GRIPPER_OPEN  # gripper opening (larger = more open); None = no events
    gripper_index: int = 0  # entry of that feature
    place_key: str | None = SIM_GOAL  # world place target (3,) used with --locator=segmentation


def pose_key(meta, camera: str) -> str:
    """The dataset's per-frame pose (world_from_camera) of ``camera``: ``observation.extrinsics.<cam>`` (the
    policy's pose input), else the simulator's ``sim.camera_extrinsics.<cam>``; neither is an error."""
    keys = CameraKeys(camera)
    for key in (keys.pose, keys.extrinsics):
        if key in meta.features:
            return key
    raise KeyError(
        f"moving the DA-CoT between cameras needs each camera's pose per frame: neither {keys.pose} nor "
        f"{keys.extrinsics} is in the dataset (features: {sorted(meta.features)}); annotate in the "
        f"camera's own frame (drop --reference_camera) or record the poses"
    )


@dataclass
class EpisodeSourceConfig:
    """Where an episode's inputs are and how the missing ones are made."""

    camera: str = "front"  # the camera whose depth, K and masks are used
    # the camera whose frame the DA-CoT is written in: the policy's reference (its first camera). None:
    # --camera. Another camera: the annotation made from --camera is moved into its frame with both
    # cameras' poses of each frame (world_from_camera: observation.extrinsics.<cam>, or the simulator's
    # sim.camera_extrinsics.<cam>), so any camera's masks can annotate a policy of another first camera
    reference_camera: str | None = None
    # "segmentation" (simulator masks), "detector" (open-vocabulary) or "state" (the simulator's object,
    # goal and end-effector positions, no image: the Meta-World recordings; data/annotation/state.py)
    locator: str = "segmentation"
    segmentation: SegmentationConfig = field(default_factory=SegmentationConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    intrinsics: IntrinsicsConfig = field(default_factory=IntrinsicsConfig)
    demo: TrajectoryKeysConfig = field(default_factory=TrajectoryKeysConfig)


def constant_intrinsics(cfg: IntrinsicsConfig, height: int, width: int) -> np.ndarray:
    if cfg.matrix is not None and cfg.fovy is not None:
        raise ValueError("give either --intrinsics.fovy or --intrinsics.matrix, not both")
    if cfg.matrix is not None:
        K = np.asarray(cfg.matrix, np.float32)
        if K.shape != (3, 3):
            raise ValueError(f"--intrinsics.matrix must be 3 x 3, got shape {K.shape}")
        return K
    from lerobot_gstvla.model.geometry import intrinsics_from_fovy

    return intrinsics_from_fovy(cfg.fovy, height, width).numpy()


class EpisodeBuilder:
    """Dataset frames of one episode -> :class:`Episode` (plus added depth and K written into the frames)."""

    def __init__(self, cfg: EpisodeSourceConfig, meta, add_depth: bool, add_k: bool):
        self.cfg, self.meta, self.fps = cfg, meta, meta.fps
        keys = CameraKeys(cfg.camera)
        self.image_key, self.depth_key, self.k_key = keys.image, keys.depth, keys.intrinsics
        if keys.depth_tensor in meta.features:  # GST-VLA's former depth key, renamed in every frame read
            logging.warning(
                "%s is GST-VLA's former depth key: the output writes it as %s", keys.depth_tensor, keys.depth
            )
        self.seg_key = cfg.segmentation.key or keys.segmentation
        self.ext_key = cfg.demo.extrinsics_key or keys.extrinsics
        self.expert = None
        if add_depth:
            from lerobot_gstvla.model.config import EncoderConfig
            from lerobot_gstvla.model.encoders import build_depth_expert

            enc = EncoderConfig(
                depth_source="expert", depth_name=cfg.depth.name, depth_input_size=cfg.depth.input_size
            )
            self.expert = build_depth_expert(enc).to(cfg.depth.device)
        shape = meta.features[self.image_key]["shape"]
        self.add_k = add_k  # write the constant K into every frame (--intrinsics.*)
        attached = (meta.features[self.image_key].get("info") or {}).get(INFO_INTRINSICS)
        if add_k:
            self.K = constant_intrinsics(cfg.intrinsics, shape[0], shape[1])
        elif attached is not None and self.k_key not in meta.features:
            self.K = np.asarray(
                attached, np.float32
            )  # K of the camera in the dataset's info (gstvla-intrinsics)
        else:
            self.K = None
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
            labels = cfg.segmentation.labels
            if labels is None:
                labels = (feats[self.seg_key].get("info") or {}).get("labels")
            if labels is None:
                raise ValueError(
                    f"{self.seg_key} has no object names (its feature info has no 'labels'): give the names "
                    f"of ids 1..n as --segmentation.labels='[\"red cube\", ...]'"
                )
            return SegmentationLocator(labels)
        if cfg.locator == "detector":
            d = cfg.detector
            return DetectorLocator(d.name, d.threshold, d.ring_fraction, d.min_height_m, d.device)
        if cfg.locator == "state":
            missing = [
                k
                for k in (cfg.demo.ee_key, SIM_OBJECT_POSES, SIM_GOAL, SIM_TARGET_OBJECT, self.ext_key)
                if k not in feats
            ]
            if missing:
                raise KeyError(
                    f"--locator=state reads the simulator's state, and the dataset lacks {missing}: record "
                    "it with gstvla-record, or use --locator=segmentation / detector"
                )
            return None
        raise ValueError(f"--locator={cfg.locator!r}: expected 'segmentation', 'detector' or 'state'")

    def state_episode(self, frames: list[dict]) -> StateEpisode:
        """The simulator's ground truth of one episode (``--locator=state``), world frame."""
        from lerobot_gstvla.data.poses import quat_to_mat

        def stack(key: str) -> np.ndarray:
            return np.stack([f[key].numpy() for f in frames]).astype(np.float64)

        ee = stack(self.cfg.demo.ee_key)
        gripper_key = self.cfg.demo.gripper_key
        return StateEpisode(
            ee_pos=ee[:, :3],
            ee_rot=np.stack([quat_to_mat(q) for q in ee[:, 3:7]]),
            gripper=(
                stack(gripper_key).reshape(len(ee), -1)[:, self.cfg.demo.gripper_index]
                if gripper_key
                else np.ones(len(ee))
            ),
            object_pos=stack(SIM_OBJECT_POSES).reshape(len(ee), -1)[:, :3],
            goal=stack(SIM_GOAL),
            world_from_camera=stack(self.ext_key),
            target_is_place=bool(frames[0][SIM_TARGET_OBJECT].item() < 0),
        )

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
        if self.add_k:
            for f in frames:
                f[self.k_key] = torch.from_numpy(self.K)

    def episode(self, frames: list[dict]) -> Episode:
        # (T, H, W) metres, 0 = invalid (also LeRobot's decoded invalid return)
        depth = metric_depth(np.stack([f[self.depth_key][0].numpy() for f in frames]).astype(np.float64))
        if self.k_key in frames[0]:
            K = np.stack([f[self.k_key].numpy() for f in frames]).astype(np.float64)  # (T, 3, 3)
        else:
            K = np.repeat(self.K[None].astype(np.float64), len(frames), axis=0)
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

    def reference_from_camera(self, frames: list[dict]) -> np.ndarray | None:
        """(T, 4, 4) from --camera's frame to --reference_camera's, inv(W_ref) W_cam per frame; None when
        the annotation stays in --camera's frame."""
        ref = self.cfg.reference_camera
        if ref is None or ref == self.cfg.camera:
            return None
        W_ref, W_cam = (
            np.stack([f[pose_key(self.meta, c)].numpy() for f in frames]).astype(np.float64)
            for c in (ref, self.cfg.camera)
        )
        return np.linalg.inv(W_ref) @ W_cam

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
        from lerobot_gstvla.data.poses import quat_to_mat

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
