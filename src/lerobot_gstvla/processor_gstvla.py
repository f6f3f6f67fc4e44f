"""Pre- and post-processing pipelines of the ``gstvla`` policy.

Pre:  rename_observations -> to_batch -> gstvla_camera (intrinsics, depth unit and validity, resize to
      the model resolution with K rescaled) -> gstvla_text (instruction and DA-CoT target tokens)
      -> device -> normalizer (observation.state and action only)
Post: unnormalizer -> cpu

LeRobot's four standard steps keep their registry names (lerobot-train and lerobot-eval pass
overrides to them). Intrinsics, depth and DA-CoT vectors are never normalised: the normalizer is
restricted to ``observation.state`` (and actions). The text step stores its tokenizer as
``tokenizer.json`` text inside ``policy_preprocessor.json``, so a checkpoint reloads offline and a
Hub push (which uploads only json / safetensors files) carries it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    TransitionKey,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from tokenizers import Tokenizer
from transformers import PreTrainedTokenizerFast

from .configuration_gstvla import (
    NORMALIZED_OBSERVATION_KEYS,
    OBS_DACOT,
    OBS_DACOT_MASK,
    OBS_DACOT_TOKENS,
    OBS_DACOT_VALID,
    OBS_DEPTH,
    OBS_INTRINSICS,
    GSTVLAConfig,
)
from .model.geometry import resize_intrinsics, valid_depth_mask
from .model.config import ReasoningConfig
from .model.text import build_tokenizer, encode_dacot, encode_instructions

# Plausible median metric depth of a scene seen by a manipulation camera (metres): outside it the
# depth is in the wrong unit, and that is an error rather than a silent 1000x.
PLAUSIBLE_MEDIAN_DEPTH_M = (0.02, 30.0)


@ProcessorStepRegistry.register(name="gstvla_camera_processor")
@dataclass
class GSTVLACameraProcessorStep(ObservationProcessorStep):
    """Brings the model camera's RGB, depth and K to the model resolution.

    - K: ``observation.intrinsics.<cam>`` from the data, else the configured constant K (given for
      the image size as stored); no K at all is an error.
    - depth: converted to metres from ``depth_unit``; 0, negative and non-finite values become 0
      (invalid); a median outside PLAUSIBLE_MEDIAN_DEPTH_M is an error naming the unit setting.
    - resize: RGB bilinear (antialiased), depth nearest (no mixed depths at edges), K rescaled. Both
      are centred on pixels (pixel j covers [j, j+1), centre j + 0.5): depth takes the source pixel
      under the target pixel's centre (``nearest-exact``; plain ``nearest`` floors ``j * scale`` and
      shifts depth towards the top-left by up to a source pixel), the frame K is rescaled in.
    """

    camera: str = "front"
    image_size: int = 224
    depth_unit: str = "m"
    intrinsics: list[list[float]] | None = None
    require_depth: bool = True

    def observation(self, obs: dict[str, Any]) -> dict[str, Any]:
        cam = self.camera
        key_img, key_depth, key_k = f"observation.images.{cam}", f"{OBS_DEPTH}.{cam}", f"{OBS_INTRINSICS}.{cam}"
        if key_img not in obs:
            raise KeyError(f"{key_img} missing from the observation (keys: {sorted(obs)})")
        img = obs[key_img]  # (B, 3, H, W) in [0, 1]
        B, _, H, W = img.shape
        K = obs.get(key_k)
        if K is None:
            if self.intrinsics is None:
                raise KeyError(f"{key_k} missing and no --policy.intrinsics entry for camera {cam!r}")
            K = torch.tensor(self.intrinsics, dtype=torch.float32, device=img.device).expand(B, 3, 3)
        K = K.to(torch.float32).reshape(B, 3, 3)
        size = (self.image_size, self.image_size)
        if key_depth in obs:
            depth = obs[key_depth].to(torch.float32).reshape(B, 1, *obs[key_depth].shape[-2:])
            if depth.shape[-2:] != (H, W):
                raise ValueError(f"{key_depth} is {tuple(depth.shape[-2:])} but {key_img} is {(H, W)}: sizes must agree")
            depth = self.to_metres(depth, key_depth)
            obs[key_depth] = F.interpolate(depth, size=size, mode="nearest-exact") if (H, W) != size else depth
        elif self.require_depth:
            raise KeyError(f"{key_depth} missing (encoder.depth_source='observation'); keys: {sorted(obs)}")
        if (H, W) != size:
            img = F.interpolate(img, size=size, mode="bilinear", antialias=True, align_corners=False).clamp(0, 1)
            K = resize_intrinsics(K, (H, W), size)
        obs[key_img], obs[key_k] = img, K
        return obs

    def to_metres(self, depth: torch.Tensor, key: str) -> torch.Tensor:
        valid = valid_depth_mask(depth)
        depth = torch.where(valid, depth, torch.zeros_like(depth))
        if self.depth_unit == "mm":
            depth = depth / 1000.0
        if valid.any():
            median = depth[valid].median().item()
            lo, hi = PLAUSIBLE_MEDIAN_DEPTH_M
            if not lo <= median <= hi:
                raise ValueError(
                    f"{key}: median depth {median:.4g} m after reading it as '{self.depth_unit}' is implausible; "
                    f"LeRobot datasets read depth in mm unless --dataset.depth_output_unit=m (then keep "
                    f"--policy.depth_unit=m), simulated envs give metres"
                )
        return depth

    def get_config(self) -> dict[str, Any]:
        return {"camera": self.camera, "image_size": self.image_size, "depth_unit": self.depth_unit,
                "intrinsics": self.intrinsics, "require_depth": self.require_depth}

    def transform_features(self, features):
        obs = features[PipelineFeatureType.OBSERVATION]
        s = self.image_size
        for key, shape in ((f"observation.images.{self.camera}", (3, s, s)), (f"{OBS_DEPTH}.{self.camera}", (1, s, s))):
            if key in obs:
                obs[key] = PolicyFeature(obs[key].type, shape)
        obs[f"{OBS_INTRINSICS}.{self.camera}"] = PolicyFeature(FeatureType.STATE, (3, 3))
        return features


@ProcessorStepRegistry.register(name="gstvla_text_processor")
@dataclass
class GSTVLATextProcessorStep(ObservationProcessorStep):
    """Tokenises the instruction (``task``) and, when present, the DA-CoT targets.

    ``observation.dacot`` / ``observation.dacot_valid`` vectors are rendered to the paper-style text
    (invalid and ablated thoughts left out) and tokenised with EOS (a frame with no valid thought gets
    an all-False mask: no CoT supervision); tokens go to
    ``observation.language.*`` and ``observation.dacot.*``.
    """

    tokenizer_json: str = ""
    pad_token: str = "<pad>"
    eos_token: str = "<eos>"
    max_instruction_tokens: int = 48
    max_cot_tokens: int = 160
    thoughts: list[str] = field(default_factory=lambda: ["c1", "c2", "c3", "c4"])
    cot_decimals: int = 2
    use_cot: bool = True

    def __post_init__(self):
        if not self.tokenizer_json:
            raise ValueError("GSTVLATextProcessorStep needs tokenizer_json (build it with make_gstvla_pre_post_processors)")
        self.tokenizer = PreTrainedTokenizerFast(
            tokenizer_object=Tokenizer.from_str(self.tokenizer_json), pad_token=self.pad_token, eos_token=self.eos_token
        )

    @classmethod
    def from_tokenizer(cls, tokenizer, **kw) -> "GSTVLATextProcessorStep":
        if not isinstance(tokenizer, PreTrainedTokenizerFast):
            raise TypeError(f"{type(tokenizer).__name__} is not a fast tokenizer; GST-VLA stores tokenizer.json")
        return cls(tokenizer_json=tokenizer.backend_tokenizer.to_str(), pad_token=tokenizer.pad_token,
                   eos_token=tokenizer.eos_token, **kw)

    def observation(self, obs: dict[str, Any]) -> dict[str, Any]:
        comp = self.transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        task = comp.get("task")
        if task is None:
            raise KeyError("the instruction 'task' is missing from the batch (a LeRobotDataset gives it per frame)")
        texts = [task] if isinstance(task, str) else list(task)
        ids, mask = encode_instructions(self.tokenizer, texts, self.max_instruction_tokens)
        obs[OBS_LANGUAGE_TOKENS], obs[OBS_LANGUAGE_ATTENTION_MASK] = ids, mask
        if self.use_cot and OBS_DACOT in obs:
            if OBS_DACOT_VALID not in obs:
                raise KeyError(f"{OBS_DACOT} is present without {OBS_DACOT_VALID}")
            vec = np.atleast_2d(obs[OBS_DACOT].detach().cpu().float().numpy())  # (B, D); a single frame is B = 1
            valid = np.atleast_2d(obs[OBS_DACOT_VALID].detach().cpu().bool().numpy())
            text_cfg = ReasoningConfig(thoughts=tuple(self.thoughts), cot_decimals=self.cot_decimals,
                                       max_cot_tokens=self.max_cot_tokens)
            obs[OBS_DACOT_TOKENS], obs[OBS_DACOT_MASK] = encode_dacot(self.tokenizer, vec, valid, text_cfg)
        return obs

    def get_config(self) -> dict[str, Any]:
        return {
            "tokenizer_json": self.tokenizer_json, "pad_token": self.pad_token, "eos_token": self.eos_token,
            "max_instruction_tokens": self.max_instruction_tokens, "max_cot_tokens": self.max_cot_tokens,
            "thoughts": list(self.thoughts), "cot_decimals": self.cot_decimals, "use_cot": self.use_cot,
        }

    def transform_features(self, features):
        obs = features[PipelineFeatureType.OBSERVATION]
        obs[OBS_LANGUAGE_TOKENS] = PolicyFeature(FeatureType.LANGUAGE, (self.max_instruction_tokens,))
        obs[OBS_LANGUAGE_ATTENTION_MASK] = PolicyFeature(FeatureType.LANGUAGE, (self.max_instruction_tokens,))
        return features


def make_gstvla_pre_post_processors(
    config: GSTVLAConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    dataset_meta=None,
    tokenizer=None,
) -> tuple[PolicyProcessorPipeline[dict[str, Any], dict[str, Any]], PolicyProcessorPipeline[PolicyAction, PolicyAction]]:
    cam = config.camera_name
    steps = make_default_policy_processor_steps(config, dataset_stats)
    steps.normalize.normalize_observation_keys = set(NORMALIZED_OBSERVATION_KEYS)
    r = config.reasoning
    camera_step = GSTVLACameraProcessorStep(
        camera=cam,
        image_size=config.encoder.image_size,
        depth_unit=config.depth_unit,
        intrinsics=config.intrinsics.get(cam),
        require_depth=config.encoder.depth_source == "observation",
    )
    text_step = GSTVLATextProcessorStep.from_tokenizer(
        tokenizer if tokenizer is not None else build_tokenizer(r),
        max_instruction_tokens=r.max_instruction_tokens, max_cot_tokens=r.max_cot_tokens,
        thoughts=list(r.thoughts), cot_decimals=r.cot_decimals, use_cot=r.use_cot,
    )
    input_steps = [steps.rename_observations, steps.add_batch_dim, camera_step, text_step, steps.to_device, steps.normalize]
    output_steps = [steps.unnormalize, steps.to_cpu]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)
