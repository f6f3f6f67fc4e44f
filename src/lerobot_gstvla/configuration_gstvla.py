"""GSTVLAConfig: the LeRobot policy config of GST-VLA, registered as ``gstvla``.

The model's sizes live in the nested dataclasses of :mod:`lerobot_gstvla.model.config` (their
defaults are the paper's numbers), so each is a CLI flag: ``--policy.gst.num_queries=64``,
``--policy.reasoning.use_cot=false``. This file adds what LeRobot needs around the model: the
training stage, per-stage learning rates, the action-chunk queue, the camera, and known intrinsics.

Presets: the defaults are the ``paper`` preset (backbones by name from the Hub). ``GSTVLAConfig.tiny()``
(and the ``policies_config/tiny_*.json`` files for ``lerobot-train --config_path``) give the offline
CPU preset.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, NormalizationMode
from lerobot.optim.optimizers import AdamWConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig
from lerobot.policies.rtc.configuration_rtc import RTCConfig

from .keys import ACTION, OBS_DACOT, OBS_DEPTH, OBS_STATE, TRAINING_ONLY_KEYS, CameraKeys
from .model.config import GSTVLAModelConfig, ModelSections
from .model.presets import TINY_POLICY, tiny_model_config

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


@PreTrainedConfig.register_subclass("gstvla")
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
    # this JSON-lines file (lerobot-eval --policy.cot_log=<eval dir>/cot.jsonl; gstvla-confidence reads it).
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
    # The RGB camera the model reads (its depth is observation.depth.<camera>, its K
    # observation.intrinsics.<camera>); None picks the only RGB camera of the input features.
    camera: str | None = None
    # Constant pinhole K per camera, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels of the image as
    # stored in the dataset, for datasets and envs without observation.intrinsics.<cam> (LIBERO, Open X).
    intrinsics: dict[str, list[list[float]]] = field(default_factory=dict)
    # Real-time chunking (LeRobot's RTC guidance of the flow); lerobot-rollout --inference.type=rtc sets it.
    rtc_config: RTCConfig | None = None
    # Depth unit of observation.depth.* as it reaches the policy. LeRobot datasets read depth back in
    # millimetres unless --dataset.depth_output_unit=m; the simulated envs give metres.
    depth_unit: str = "m"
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
        if self.depth_unit not in ("m", "mm"):
            raise ValueError(f"depth_unit={self.depth_unit!r}; expected 'm' or 'mm'")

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
    def tiny(cls, **overrides) -> GSTVLAConfig:
        """The offline CPU preset (lerobot_gstvla.model.presets); keyword arguments override fields."""
        return cls(**{**tiny_model_config().sections(), **TINY_POLICY, **overrides})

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
    def stage_lr(self) -> float:
        return {1: self.stage1_lr, 2: self.stage2_lr, 3: self.stage3_lr}[self.stage]

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.stage_lr, weight_decay=self.weight_decay, grad_clip_norm=self.grad_clip_norm
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        return CosineDecayWithWarmupSchedulerConfig(
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
            peak_lr=self.stage_lr,
            decay_lr=self.stage_lr * self.scheduler_decay_lr_ratio,
        )

    def rgb_camera_keys(self) -> list[str]:
        return [
            k
            for k, f in self.input_features.items()
            if f.type is FeatureType.VISUAL and not k.startswith(OBS_DEPTH)
        ]

    @property
    def camera_name(self) -> str:
        """The camera the model reads: ``camera`` or the only RGB camera of the input features."""
        if self.camera is not None:
            return self.camera
        cams = self.rgb_camera_keys()
        if len(cams) != 1:
            raise ValueError(f"RGB cameras {cams}: set --policy.camera=<name> to pick the one GST-VLA reads")
        return CameraKeys.camera_of(cams[0])

    def validate_features(self) -> None:
        """Checks the inputs GST-VLA needs, and removes the training-only DA-CoT targets from the input
        features (the text processor reads them from the batch when a dataset has them)."""
        for key in TRAINING_ONLY_KEYS:
            self.input_features.pop(key, None)
        cam = self.camera_name
        keys = CameraKeys(cam)
        image_key = keys.image
        if image_key not in self.input_features:
            raise ValueError(
                f"camera {cam!r}: {image_key} is not among the input features {sorted(self.input_features)}"
            )
        if OBS_STATE not in self.input_features:
            raise ValueError(f"GST-VLA needs {OBS_STATE} (proprioception); the dataset/env has none")
        if self.encoder.depth_source == "observation" and keys.depth not in self.input_features:
            raise ValueError(
                f"encoder.depth_source='observation' but {keys.depth} is not an input feature; record depth, "
                f"add it with gstvla-annotate, or set --policy.encoder.depth_source=expert"
            )
        if keys.intrinsics not in self.input_features and cam not in self.intrinsics:
            raise ValueError(
                f"no intrinsics for camera {cam!r}: the data has no {keys.intrinsics} and "
                f"--policy.intrinsics has no entry {cam!r}; give K as --policy.intrinsics='{{{cam}: [[fx,0,cx],[0,fy,cy],[0,0,1]]}}'"
            )

    def set_dataset_feature_metadata(self, features: dict) -> None:
        """Called by LeRobot's ``make_policy`` with the training dataset's features (lerobot-train), before
        any step: stages 2 and 3 train the DA-CoT, so the dataset must carry its annotations."""
        if (
            self.stage >= 2
            and self.reasoning.use_cot
            and self.loss.cot_weight > 0
            and OBS_DACOT not in features
        ):
            raise ValueError(
                f"--policy.stage={self.stage} trains the DA-CoT but the dataset has no {OBS_DACOT}: annotate it "
                f"with gstvla-annotate, or set --policy.reasoning.use_cot=false for the no-DA-CoT ablation"
            )

    def architecture(self) -> dict:
        """Flat {"section.field": value} of the model config minus NOT_ARCHITECTURE (JSON-ready)."""
        flat = {}
        for section, value in asdict(self.model_config()).items():
            items = value.items() if isinstance(value, dict) else [(None, value)]
            for name, v in items:
                key = section if name is None else f"{section}.{name}"
                if section not in NOT_ARCHITECTURE and key not in NOT_ARCHITECTURE:
                    flat[key] = json.loads(json.dumps(v, default=str))
        return flat

    def model_config(self) -> GSTVLAModelConfig:
        state = self.input_features[OBS_STATE].shape[0]
        action = self.output_features[ACTION].shape[0]
        return GSTVLAModelConfig(**self.sections(), state_dim=state, action_dim=action)
