"""GSTVLAConfig: the LeRobot policy config of GST-VLA, registered as ``gstvla``.

The model's sizes live in the nested dataclasses of :mod:`lerobot_gstvla.model.config` (their
defaults are the paper's numbers), so each is a CLI flag: ``--policy.gst.num_queries=64``,
``--policy.reasoning.use_cot=false``. This file adds what LeRobot needs around the model: the
training stage, per-stage learning rates, the action-chunk queue, the cameras, and known intrinsics
and camera poses.

Presets: ``GSTVLAConfig.paper()`` (the defaults, backbones by name from the Hub, with the preset's
``reasoning.decode``) and ``GSTVLAConfig.tiny()``, the offline CPU preset; the
``policies_config/{paper,tiny}_*.json`` files hold them for ``lerobot-train --config_path``.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict, dataclass, field

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, NormalizationMode
from lerobot.optim.optimizers import AdamWConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig
from lerobot.policies.rtc.configuration_rtc import RTCConfig

from lerobot_gstvla.keys import (
    ACTION,
    DEPTH_SUFFIX,
    INFO_DEPTH_SCALE,
    INFO_INTRINSICS,
    OBS_DACOT,
    OBS_DEPTH_TENSOR,
    OBS_IMAGES,
    OBS_STATE,
    TRAINING_ONLY_KEYS,
    CameraKeys,
)
from lerobot_gstvla.model.config import GSTVLAModelConfig, ModelSections
from lerobot_gstvla.model.presets import TINY_POLICY, fast_training, paper_model_config, tiny_model_config

DEPTH_UNITS = ("auto", "m", "mm")
# A principal point this far from the image centre (as a fraction of the image size) is a K made for
# images of another resolution: every real camera has its principal point within a few percent of it.
MAX_PRINCIPAL_POINT_OFFSET = 0.25
# Written next to model.safetensors: the settings that define what the weights compute (architecture()).
ARCHITECTURE_FILE = "gstvla_architecture.json"
# Settings of the model config that do not change what trained weights compute: training-only terms
# and run-time knobs. Everything else is architecture.
NOT_ARCHITECTURE = (
    "loss",
    "render",
    "reasoning.max_cot_tokens",
    "reasoning.lora_dropout",
    "reasoning.decode",
    "expert.num_inference_steps",
    "expert.sample_noise_scale",
    "expert.temporal_ensemble_coeff",
    "expert.load_balance_weight",
    "expert.time_sampling",
    "expert.time_beta_alpha",
    "expert.time_beta_beta",
    "expert.time_min",
    "reasoning.lm_name",
)  # the LM's weights are in the checkpoint; the encoders' are not


POLICY_TYPE = "gstvla"  # --policy.type, the config's registered name and the policy's name


@PreTrainedConfig.register_subclass(POLICY_TYPE)
@dataclass
class GSTVLAConfig(PreTrainedConfig, ModelSections):
    # The model's six sections (encoder, gst, render, reasoning, expert, loss) are inherited from
    # ModelSections (docs/method.md §1-7; paper numbers as defaults): --policy.gst.num_queries=64.

    # --- training protocol (docs/method.md §7, stage table in docs/design.md) ---
    # Stage 1: GST + action expert (LM frozen, no CoT); 2: + LoRA, DA-CoT cross-attention, CoT loss;
    # 3: everything that is not a frozen encoder. Each stage is its own lerobot-train run.
    stage: int = 1
    # Peak learning rate per stage (paper: 3e-4, 1e-4, 3e-5).
    stage1_lr: float = 3e-4
    stage2_lr: float = 1e-4
    stage3_lr: float = 3e-5
    # Stage 3 option: keep the LM base frozen and train only its LoRA adapters.
    stage3_lm_lora_only: bool = False
    # Train the LM base weights (embedding/head, norms, blocks) already in stage 2. None: exactly when the
    # LM has random weights (reasoning.lm_config), since LoRA cannot teach a random LM a language: with
    # its tied head and final norm frozen the DA-CoT loss stays above ~4.4 nats per token. The paper's
    # stage 2 (a pretrained LM, base frozen) is the None of an LM loaded by name.
    stage2_train_lm_base: bool | None = None
    # Memory (MiB) for the frozen encoders' outputs kept between training steps, keyed by the dataset's
    # frame index (model.encoders.FrozenFeatureCache); 0 = encode every frame at every step.
    feature_cache_mb: int = 0
    # Inference: append every generated DA-CoT, with its run-time confidence (dacot/confidence.py), to
    # this JSON-lines file (lerobot-eval --policy.cot_log=<eval dir>/cot.jsonl; python -m lerobot_gstvla.experiments.cot_success reads it).
    cot_log: str | None = None
    weight_decay: float = 1e-2
    grad_clip_norm: float = 1.0
    # Cosine schedule with linear warmup; LeRobot shrinks both to runs shorter than decay steps.
    scheduler_warmup_steps: int = 1000
    scheduler_decay_steps: int = 80_000
    scheduler_decay_lr_ratio: float = 0.1

    # --- LeRobot plumbing ---
    # Chunk length comes from expert.chunk_size (L_act = 10); actions executed per inference:
    n_action_steps: int = 1
    # The RGB cameras the model reads (--policy.cameras='["front","wrist"]'; docs/method.md §9): each one's
    # depth is LeRobot's observation.images.<cam>_depth, its K observation.intrinsics.<cam> (per frame),
    # the dataset's camera.intrinsics (gstvla-intrinsics) or --policy.intrinsics. The first is the
    # reference camera: the DA-CoT's and the state's frame, into which the other cameras' Gaussians are
    # moved where every camera's pose is known (observation.extrinsics.<cam> per frame, or
    # --policy.extrinsics). Empty: every RGB camera of the input features, in dataset order.
    cameras: list[str] = field(default_factory=list)
    # The one-camera form of ``cameras`` (checkpoints saved before it): camera=front is cameras=[front].
    camera: str | None = None
    # Constant pinhole K per camera, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels of the image as
    # stored in the dataset, for datasets and envs without per-frame K. lerobot-train fills it from the
    # dataset's camera.intrinsics, so the checkpoint carries K to a robot, whose cameras give none.
    intrinsics: dict[str, list[list[float]]] = field(default_factory=dict)
    # Constant pose world_from_camera (4 x 4, OpenCV axes, metres) per camera, for fixed cameras of data
    # without per-frame poses (observation.extrinsics.<cam>): a calibrated front + side rig.
    extrinsics: dict[str, list[list[float]]] = field(default_factory=dict)
    # Metres per raw depth unit of a camera whose sensor does not count millimetres, as LeRobot assumes
    # for integer depth (RealSense D405: 0.0001); filled from the dataset's camera.depth_scale.
    depth_scale: dict[str, float] = field(default_factory=dict)
    # Real-time chunking (LeRobot's RTC guidance of the flow); lerobot-rollout --inference.type=rtc sets it.
    rtc_config: RTCConfig | None = None
    # Unit of the depth maps as they reach the policy: "auto" reads each image as metres or millimetres,
    # whichever gives a plausible scene depth (LeRobot decodes datasets to mm unless
    # --dataset.depth_output_unit=m, robots give raw mm, the simulated envs metres); "m" or "mm" declare
    # it, and depth in the other unit is then an error.
    depth_unit: str = "auto"
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,  # encoders normalise RGB themselves; depth is metric
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )

    def __post_init__(self):
        super().__post_init__()
        if self.stage not in (1, 2, 3):
            raise ValueError(f"stage={self.stage}; GST-VLA trains in stages 1, 2 and 3")
        if not 1 <= self.n_action_steps <= self.chunk_size:
            raise ValueError(
                f"n_action_steps={self.n_action_steps} must be in [1, chunk_size={self.chunk_size}]"
            )
        if self.expert.temporal_ensemble_coeff is not None and self.n_action_steps != 1:
            raise ValueError(
                "temporal ensembling (expert.temporal_ensemble_coeff) queries the policy every step: set "
                "n_action_steps=1, or expert.temporal_ensemble_coeff=null to execute chunks open loop"
            )
        if self.feature_cache_mb < 0:
            raise ValueError(f"feature_cache_mb={self.feature_cache_mb} must be >= 0 (0 turns the cache off)")
        for cam, K in self.intrinsics.items():
            square = (
                isinstance(K, (list, tuple))
                and len(K) == 3
                and all(isinstance(r, (list, tuple)) and len(r) == 3 for r in K)
            )
            if not square or not all(isinstance(v, (int, float)) and math.isfinite(v) for r in K for v in r):
                raise ValueError(
                    f"--policy.intrinsics[{cam!r}]={K!r}: give a finite 3 x 3 K, "
                    f"[[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels"
                )
        for cam, T in self.extrinsics.items():
            check_pose(T, f"--policy.extrinsics[{cam!r}]")
        if self.cameras:
            if len(set(self.cameras)) != len(self.cameras):
                raise ValueError(f"--policy.cameras={self.cameras}: name each camera once")
            if self.camera is not None and [self.camera] != list(self.cameras):
                raise ValueError(
                    f"--policy.camera={self.camera!r} and --policy.cameras={self.cameras} disagree: give cameras only"
                )
        if self.depth_unit not in DEPTH_UNITS:
            raise ValueError(f"depth_unit={self.depth_unit!r}; expected one of {DEPTH_UNITS}")
        for cam, scale in self.depth_scale.items():
            if not (isinstance(scale, (int, float)) and 0 < scale < 1):
                raise ValueError(
                    f"--policy.depth_scale[{cam!r}]={scale!r}: give the metres per raw depth unit of that "
                    "camera (a RealSense D405: 0.0001, a D435: 0.001)"
                )

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, **kwargs) -> GSTVLAConfig:
        """LeRobot's loader, with a broken ``config.json`` named in the error (JSON or field errors)."""
        from draccus.utils import DraccusException

        try:
            return super().from_pretrained(pretrained_name_or_path, **kwargs)
        except (json.JSONDecodeError, DraccusException) as err:
            raise ValueError(
                f"{pretrained_name_or_path}/config.json cannot be read as a GST-VLA config "
                f"({type(err).__name__}: {err}); download or save the checkpoint again"
            ) from err

    @classmethod
    def paper(cls, **overrides) -> GSTVLAConfig:
        """The paper preset (lerobot_gstvla.model.presets): the defaults, with the preset's
        ``reasoning.decode``; keyword arguments override fields."""
        return cls(**{**paper_model_config().sections(), **overrides})

    @classmethod
    def tiny(cls, **overrides) -> GSTVLAConfig:
        """The offline CPU preset (lerobot_gstvla.model.presets); keyword arguments override fields."""
        return cls(**{**tiny_model_config().sections(), **TINY_POLICY, **overrides})

    @classmethod
    def tiny_training(cls, **overrides) -> GSTVLAConfig:
        """The tiny preset on its fastest measured training path (``model.presets.fast_training``), as
        ``policies_config/tiny_stage1.json`` holds it."""
        return cls(**{**fast_training(tiny_model_config()).sections(), **TINY_POLICY, **overrides})

    # ---- what LeRobot reads ----------------------------------------------------------------------

    @property
    def chunk_size(self) -> int:
        return self.expert.chunk_size

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None

    @property
    def lm_base_trains_in_stage2(self) -> bool:
        """``stage2_train_lm_base`` resolved: by default, only a randomly initialised LM trains its base."""
        if self.stage2_train_lm_base is not None:
            return self.stage2_train_lm_base
        return self.reasoning.lm_config is not None

    @property
    def trains_cot(self) -> bool:
        """This stage trains the DA-CoT: stages 2 and 3 (the stage table of docs/design.md), unless the
        chain is off (``reasoning.use_cot=false``, the no-DA-CoT ablation) or L_CoT has no weight. The
        training batches then carry the DA-CoT targets (``observation.dacot``, tokenised by the processor)."""
        return self.stage >= 2 and super().trains_cot

    @property
    def stage_lr(self) -> float:
        return {1: self.stage1_lr, 2: self.stage2_lr, 3: self.stage3_lr}[self.stage]

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.stage_lr,
            weight_decay=self.weight_decay,
            grad_clip_norm=self.grad_clip_norm,
            fused=self.loss.fused_adamw or None,  # None: torch's default implementation
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        return CosineDecayWithWarmupSchedulerConfig(
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
            peak_lr=self.stage_lr,
            decay_lr=self.stage_lr * self.scheduler_decay_lr_ratio,
        )

    def rgb_camera_keys(self) -> list[str]:
        """The RGB cameras among the input features: visual features with three channels (a
        single-channel one is a depth map, as LeRobot's ``hw_to_dataset_features`` flags it)."""
        return [k for k, f in self.input_features.items() if f.type is FeatureType.VISUAL and f.shape[0] != 1]

    def depth_map_keys(self) -> list[str]:
        return [k for k, f in self.input_features.items() if f.type is FeatureType.VISUAL and f.shape[0] == 1]

    @property
    def camera_names(self) -> list[str]:
        """The cameras the model reads: ``cameras``, ``camera``, or every RGB camera of the input
        features in their order."""
        if self.cameras:
            return list(self.cameras)
        if self.camera is not None:
            return [self.camera]
        cams = [CameraKeys.camera_of(k) for k in self.rgb_camera_keys()]
        if not cams:
            raise ValueError(
                f"no RGB camera among the input features {sorted(self.input_features)}: GST-VLA reads "
                "observation.images.<cam> (3 channels) with its depth observation.images.<cam>_depth"
            )
        return cams

    @property
    def camera_name(self) -> str:
        """The reference camera: the first of ``camera_names``, whose frame the DA-CoT and the state use."""
        return self.camera_names[0]

    def camera_pose_sources(self) -> dict[str, str]:
        """Where each camera's pose comes from: its per-frame observation.extrinsics.<cam> or the constant
        --policy.extrinsics entry; cameras with neither are left out."""
        out = {}
        for cam in self.camera_names:
            if CameraKeys(cam).pose in self.input_features:
                out[cam] = CameraKeys(cam).pose
            elif cam in self.extrinsics:
                out[cam] = f"--policy.extrinsics[{cam!r}]"
        return out

    @property
    def fuses_cameras(self) -> bool:
        """Several cameras, every one with a pose: their Gaussians are moved into the first camera's
        frame. Otherwise each camera's Gaussians stay in its own frame (the camera embedding says which)."""
        cams = self.camera_names
        return len(cams) > 1 and len(self.camera_pose_sources()) == len(cams)

    def adopt_tensor_depth_key(self) -> None:
        """Checkpoints of GST-VLA before it took LeRobot's depth key, and the envs through LeRobot's
        simulator layer, name the depth of ``<cam>`` ``observation.depth.<cam>``: read as
        ``observation.images.<cam>_depth`` (the camera step renames it in every batch). A dataset of the
        former key is renamed with LeRobot's ``--rename_map`` (set_dataset_feature_metadata says so)."""
        for key in [
            k for k in self.input_features if CameraKeys.is_depth(k) and not k.startswith(OBS_IMAGES)
        ]:
            new = CameraKeys(CameraKeys.camera_of(key)).depth
            logging.info("%s is read as LeRobot's depth-camera key %s", key, new)
            self.input_features = {new if k == key else k: f for k, f in self.input_features.items()}

    def validate_features(self) -> None:
        """Checks the inputs GST-VLA needs, and removes the training-only DA-CoT targets (the text processor
        reads them from the batch when a dataset has them) and any environment state from the input
        features."""
        for key in TRAINING_ONLY_KEYS:
            self.input_features.pop(key, None)
        # a simulator's full state (observation.environment_state of LeRobot's sim datasets, e.g.
        # lerobot/metaworld_mt50): ground truth a robot never gives, not an input of GST-VLA
        for key in [k for k, f in self.input_features.items() if f.type is FeatureType.ENV]:
            self.input_features.pop(key)
        self.adopt_tensor_depth_key()
        for key in self.depth_map_keys():
            rgb = key.removesuffix(DEPTH_SUFFIX)
            if not key.endswith(DEPTH_SUFFIX) or rgb not in self.input_features:
                raise ValueError(
                    f"depth map {key} has no RGB camera: GST-VLA lifts the RGB of <cam> with the depth "
                    f"observation.images.<cam>{DEPTH_SUFFIX}, and {rgb if key.endswith(DEPTH_SUFFIX) else key} "
                    f"is not an RGB input (RGB cameras: {self.rgb_camera_keys()}); record the camera's colour "
                    "stream too, or drop the depth map from the dataset"
                )
        for cam in self.camera_names:
            self.validate_camera(cam)
        if OBS_STATE not in self.input_features:
            raise ValueError(f"GST-VLA needs {OBS_STATE} (proprioception); the dataset/env has none")
        if ACTION not in self.output_features:
            raise ValueError(
                f"GST-VLA needs the output feature '{ACTION}' (the robot's command; LeRobot's datasets and envs "
                f"name it so), and the output features are {sorted(self.output_features)}: give the "
                f"policy an '{ACTION}' output feature (a dataset records the commands under it)"
            )
        poses = self.camera_pose_sources()
        if len(self.camera_names) > 1 and 0 < len(poses) < len(self.camera_names):
            logging.warning(
                "cameras %s: only %s have a pose (observation.extrinsics.<cam> or --policy.extrinsics), so "
                "every camera's Gaussians stay in its own frame; give every camera's pose to fuse them",
                self.camera_names,
                sorted(poses),
            )

    def validate_camera(self, cam: str) -> None:
        """One camera's RGB, depth and K are there (or configured), with the fix named if not."""
        keys = CameraKeys(cam)
        image_key = keys.image
        if image_key not in self.input_features:
            raise ValueError(
                f"camera {cam!r}: {image_key} is not among the input features {sorted(self.input_features)}; "
                f"--policy.cameras names the RGB cameras to read (the data has "
                f"{[CameraKeys.camera_of(k) for k in self.rgb_camera_keys()]})"
            )
        if self.encoder.depth_source == "observation" and keys.depth not in self.input_features:
            with_depth = [c for c in self.camera_names if CameraKeys(c).depth in self.input_features]
            leave_out = (
                f"read only the cameras with depth (--policy.cameras='{json.dumps(with_depth)}'), "
                if with_depth
                else ""
            )
            raise ValueError(
                f"encoder.depth_source='observation' but the data has no depth of camera {cam!r} "
                f"({keys.depth}, LeRobot's depth-camera key); record the camera with depth (a RealSense with "
                f"use_depth: true), {leave_out}or set --policy.encoder.depth_source=expert to predict it"
            )
        if keys.intrinsics not in self.input_features and cam not in self.intrinsics:
            raise ValueError(
                f"no intrinsics for camera {cam!r}: the data has no {keys.intrinsics} and no "
                f"{INFO_INTRINSICS} in the info of {image_key} (attach K with gstvla-intrinsics), and "
                f"--policy.intrinsics has no entry {cam!r}; give K as "
                f"--policy.intrinsics='{{\"{cam}\": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]}}' (JSON)"
            )
        if cam in self.intrinsics and keys.intrinsics not in self.input_features:
            _, height, width = self.input_features[image_key].shape
            check_principal_point(self.intrinsics[cam], height, width, f"--policy.intrinsics[{cam!r}]")

    def set_dataset_feature_metadata(self, features: dict) -> None:
        """Called by LeRobot's ``make_policy`` with the training dataset's features (lerobot-train), before
        any step: the camera's K and depth scale recorded in the dataset (``gstvla-intrinsics``) become
        the config's, so the checkpoint carries them; stages 2 and 3 train the DA-CoT, so the dataset must
        carry its annotations."""
        if self.trains_cot and OBS_DACOT not in features:
            raise ValueError(
                f"--policy.stage={self.stage} trains the DA-CoT but the dataset has no {OBS_DACOT}: annotate it "
                f"with gstvla-annotate, or set --policy.reasoning.use_cot=false for the no-DA-CoT ablation"
            )
        frame = ((features.get(OBS_DACOT) or {}).get("info") or {}).get("frame")  # gstvla-annotate's
        if self.trains_cot and frame is not None and frame != self.camera_name:
            raise ValueError(
                f"the dataset's {OBS_DACOT} is in the {frame} camera's frame, but the policy's DA-CoT is in "
                f"its first camera's ({self.camera_name}, of {self.camera_names}): annotate again with "
                f"gstvla-annotate --reference_camera={self.camera_name}, or put {frame} first in "
                f"--policy.cameras"
            )
        former = {
            k: CameraKeys(CameraKeys.camera_of(k)).depth
            for k in features
            if k.startswith(f"{OBS_DEPTH_TENSOR}.")
        }
        if former:
            raise ValueError(
                f"the dataset holds depth under GST-VLA's former key {sorted(former)}, not LeRobot's "
                f"{sorted(former.values())}: train on it with --rename_map='{json.dumps(former)}' (LeRobot "
                "renames it in every batch), or record it again with gstvla-record"
            )
        for key in self.rgb_camera_keys():
            cam = CameraKeys.camera_of(key)
            keys = CameraKeys(cam)
            K = ((features.get(key) or {}).get("info") or {}).get(INFO_INTRINSICS)
            if K is not None and cam not in self.intrinsics and keys.intrinsics not in features:
                self.intrinsics[cam] = [[float(v) for v in row] for row in K]
            scale = ((features.get(keys.depth) or {}).get("info") or {}).get(INFO_DEPTH_SCALE)
            if scale is not None and cam not in self.depth_scale:
                self.depth_scale[cam] = float(scale)

    def architecture(self) -> dict:
        """Flat {"section.field": value} of the model config minus NOT_ARCHITECTURE (JSON-ready); a
        one-camera model records no camera fields (it is the model of checkpoints before them)."""
        flat = {}
        for section, value in asdict(self.model_config()).items():
            items = value.items() if isinstance(value, dict) else [(None, value)]
            for name, v in items:
                key = section if name is None else f"{section}.{name}"
                if section not in NOT_ARCHITECTURE and key not in NOT_ARCHITECTURE:
                    flat[key] = json.loads(json.dumps(v, default=str))
        if flat["num_cameras"] == 1:
            del flat["num_cameras"], flat["camera_poses"]
        return flat

    def model_config(self) -> GSTVLAModelConfig:
        state = self.input_features[OBS_STATE].shape[0]
        action = self.output_features[ACTION].shape[0]
        return GSTVLAModelConfig(
            **self.sections(),
            state_dim=state,
            action_dim=action,
            num_cameras=len(self.camera_names),
            camera_poses=self.fuses_cameras,
        )


def check_principal_point(K, height: int, width: int, where: str) -> None:
    """K's principal point lies near the centre of the (height, width) images it is given for; else K was
    made for another resolution (a K of 640 x 480 images on 256 x 256 ones), named in the error."""
    cx, cy = float(K[0][2]), float(K[1][2])
    if abs(cx - width / 2) > MAX_PRINCIPAL_POINT_OFFSET * width or abs(cy - height / 2) > (
        MAX_PRINCIPAL_POINT_OFFSET * height
    ):
        raise ValueError(
            f"{where}: principal point (cx, cy) = ({cx:.1f}, {cy:.1f}) is far from the centre of the "
            f"{width} x {height} images: K for images of about {2 * cx:.0f} x {2 * cy:.0f} px? Give K for "
            f"the images as stored (gstvla-intrinsics rescales a calibration to them)"
        )


def check_pose(T, where: str) -> None:
    """A world_from_camera pose: a finite 4 x 4 rigid transform, [[R, t], [0, 0, 0, 1]] with R a rotation
    (orthonormal, det +1, to 1e-3), named in the error."""
    import numpy as np

    M = np.asarray(T, dtype=np.float64) if isinstance(T, (list, tuple)) else None
    fix = "give world_from_camera as [[R, t], [0, 0, 0, 1]] in metres, OpenCV camera axes (x right, y down, z forward)"
    if M is None or M.shape != (4, 4) or not np.isfinite(M).all():
        raise ValueError(f"{where}={T!r}: not a finite 4 x 4 matrix; {fix}")
    R = M[:3, :3]
    if (
        np.abs(M[3] - [0, 0, 0, 1]).max() > 1e-6
        or np.abs(R @ R.T - np.eye(3)).max() > 1e-3
        or np.linalg.det(R) < 0
    ):
        raise ValueError(
            f"{where}: not a rigid transform (rotation orthonormal with det +1, last row 0 0 0 1); {fix}"
        )
