"""The ``gstvla_text_processor`` step: the instruction and the DA-CoT targets as tokens."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    ObservationProcessorStep,
    ProcessorStepRegistry,
    TransitionKey,
)
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from tokenizers import Tokenizer
from transformers import PreTrainedTokenizerFast

from lerobot_gstvla.keys import (
    FRAME_ACTION_IS_PAD,
    OBS_DACOT,
    OBS_DACOT_MASK,
    OBS_DACOT_TOKENS,
    OBS_DACOT_VALID,
)
from lerobot_gstvla.model.config import ReasoningConfig
from lerobot_gstvla.model.text import encode_dacot, encode_instructions

# DA-CoT target values are metres and unit vectors; anything larger is a corrupt annotation.
DACOT_MAX_ABS = 10.0


@ProcessorStepRegistry.register(name="gstvla_text_processor")
@dataclass
class GSTVLATextProcessorStep(ObservationProcessorStep):
    """Tokenises the instruction (``task``) and, when present, the DA-CoT targets.

    ``observation.dacot`` / ``observation.dacot_valid`` vectors are rendered to the paper-style text
    (invalid and ablated thoughts left out) and tokenised with EOS (a frame with no valid thought gets
    an all-False mask: no CoT supervision); tokens go to
    ``observation.language.*`` and ``observation.dacot.*``. The token budgets, the kept thoughts and the
    text format are those of the policy's ``reasoning`` config, saved with the step.
    """

    tokenizer_json: str = ""
    pad_token: str = "<pad>"
    eos_token: str = "<eos>"
    reasoning: ReasoningConfig = field(default_factory=ReasoningConfig)

    def __post_init__(self):
        if isinstance(self.reasoning, dict):  # as read back from policy_preprocessor.json
            saved = dict(self.reasoning)
            saved["thoughts"] = tuple(saved.get("thoughts", ReasoningConfig.thoughts))
            self.reasoning = ReasoningConfig(**saved)
        if not self.tokenizer_json:
            raise ValueError(
                "GSTVLATextProcessorStep needs tokenizer_json (build it with make_gstvla_pre_post_processors)"
            )
        self.tokenizer = PreTrainedTokenizerFast(
            tokenizer_object=Tokenizer.from_str(self.tokenizer_json),
            pad_token=self.pad_token,
            eos_token=self.eos_token,
        )

    @classmethod
    def from_tokenizer(cls, tokenizer, **kw) -> GSTVLATextProcessorStep:
        if not isinstance(tokenizer, PreTrainedTokenizerFast):
            raise TypeError(
                f"{type(tokenizer).__name__} is not a fast tokenizer; GST-VLA stores tokenizer.json"
            )
        return cls(
            tokenizer_json=tokenizer.backend_tokenizer.to_str(),
            pad_token=tokenizer.pad_token,
            eos_token=tokenizer.eos_token,
            **kw,
        )

    def observation(self, obs: dict[str, Any]) -> dict[str, Any]:
        comp = self.transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        task = comp.get("task")
        if task is None:
            raise KeyError(
                "the instruction 'task' is missing from the batch (a LeRobotDataset gives it per frame)"
            )
        batch = self._batch_size(obs)
        if isinstance(task, str):
            texts = [task]
        elif isinstance(task, (list, tuple)):
            texts = list(task)
        else:
            raise TypeError(
                f"'task' is {type(task).__name__} {task!r}; GST-VLA needs the instruction as a string, or a "
                "list of one string per frame"
            )
        if (
            len(texts) == 1
        ):  # one instruction for the whole batch (LeRobot's to_batch wraps a string in a list)
            texts = texts * batch
        if len(texts) != batch:
            raise ValueError(
                f"'task' has {len(texts)} instructions for a batch of {batch}: give one per frame, "
                f"or one string for all"
            )
        no_robot = comp.get(FRAME_ACTION_IS_PAD)  # depth-only scene frames have no instruction
        no_robot = [False] * batch if no_robot is None else no_robot.reshape(-1).tolist()
        empty = [
            i
            for i, t in enumerate(texts)
            if (not isinstance(t, str) or not t.strip()) and not (no_robot[i] and t == "")
        ]
        if empty:
            raise ValueError(
                f"'task' is empty (or not a string) for frames {empty}; GST-VLA needs an instruction"
            )
        ids, mask = encode_instructions(self.tokenizer, texts, self.reasoning.max_instruction_tokens)
        obs[OBS_LANGUAGE_TOKENS], obs[OBS_LANGUAGE_ATTENTION_MASK] = ids, mask
        if self.reasoning.use_cot and OBS_DACOT in obs:
            if OBS_DACOT_VALID not in obs:
                raise KeyError(f"{OBS_DACOT} is present without {OBS_DACOT_VALID}")
            vec = np.atleast_2d(
                obs[OBS_DACOT].detach().cpu().float().numpy()
            )  # (B, D); a single frame is B = 1
            valid = np.atleast_2d(obs[OBS_DACOT_VALID].detach().cpu().bool().numpy())
            bad = ~(np.isfinite(vec) & (np.abs(vec) <= DACOT_MAX_ABS)) & valid
            if bad.any():
                rows = sorted(set(np.nonzero(bad)[0].tolist()))
                raise ValueError(
                    f"{OBS_DACOT}: valid entries that are non-finite or beyond +-{DACOT_MAX_ABS} "
                    f"(metres, unit vectors) in rows {rows} of the batch (e.g. {vec[bad][:3].tolist()}): "
                    f"a corrupt annotation; re-run gstvla-annotate or mark them invalid"
                )
            obs[OBS_DACOT_TOKENS], obs[OBS_DACOT_MASK] = encode_dacot(
                self.tokenizer, vec, valid, self.reasoning
            )
        return obs

    @staticmethod
    def _batch_size(obs: dict[str, Any]) -> int:
        for value in obs.values():
            if isinstance(value, torch.Tensor) and value.ndim >= 1:
                return value.shape[0]
        return 1

    def get_config(self) -> dict[str, Any]:
        return {
            "tokenizer_json": self.tokenizer_json,
            "pad_token": self.pad_token,
            "eos_token": self.eos_token,
            "reasoning": json.loads(json.dumps(asdict(self.reasoning))),
        }

    def transform_features(self, features):
        obs = features[PipelineFeatureType.OBSERVATION]
        obs[OBS_LANGUAGE_TOKENS] = PolicyFeature(
            FeatureType.LANGUAGE, (self.reasoning.max_instruction_tokens,)
        )
        obs[OBS_LANGUAGE_ATTENTION_MASK] = PolicyFeature(
            FeatureType.LANGUAGE, (self.reasoning.max_instruction_tokens,)
        )
        return features
