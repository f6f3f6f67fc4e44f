"""Pre- and post-processing pipelines of the ``gstvla`` policy, and the checks of a saved one on loading.

Pre:  rename_observations -> to_batch -> gstvla_observation_check (``check_processor.py``: every camera
      there; RGB dtype, layout, range and finiteness; state width and finiteness) -> gstvla_camera, one
      per camera (``camera_processor.py``: intrinsics and pose checked, depth unit and validity by
      ``depth_units.py``, resize to the model resolution with K rescaled) -> gstvla_text
      (``text_processor.py``: instruction and DA-CoT target tokens) -> device -> normalizer
      (observation.state and action only)
Post: unnormalizer -> cpu

LeRobot's four standard steps keep their registry names (lerobot-train and lerobot-eval pass
overrides to them). Intrinsics, depth and DA-CoT vectors are never normalised: the normalizer is
restricted to ``observation.state`` (and actions). The text step stores its tokenizer as
``tokenizer.json`` text inside ``policy_preprocessor.json``, so a checkpoint reloads offline and a
Hub push (which uploads only json / safetensors files) carries it. A saved pipeline is checked before
LeRobot builds it (:func:`check_processor_file`, :func:`check_normaliser_stats`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from lerobot.processor import (
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)
from lerobot.utils.constants import OBS_STATE

from lerobot_gstvla.keys import (
    NORMALIZED_OBSERVATION_KEYS,
)
from lerobot_gstvla.model.text import build_tokenizer
from lerobot_gstvla.policy.camera_processor import (
    GSTVLACameraProcessorStep,
    camera_inputs,
    camera_step,
    camera_steps,
)
from lerobot_gstvla.policy.check_processor import GSTVLAObservationCheckStep
from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig
from lerobot_gstvla.policy.text_processor import GSTVLATextProcessorStep

__all__ = [
    "GSTVLACameraProcessorStep",
    "GSTVLAObservationCheckStep",
    "GSTVLATextProcessorStep",
    "camera_inputs",
    "camera_step",
    "camera_steps",
    "make_gstvla_pre_post_processors",
    "make_gstvla_pre_post_processors_from_pretrained",
]

# Fields of the text step's saved config before it stored the whole reasoning config.
LEGACY_TEXT_FIELDS = ("max_instruction_tokens", "max_cot_tokens", "thoughts", "cot_decimals", "use_cot")


def make_gstvla_pre_post_processors(
    config: GSTVLAConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    dataset_meta=None,
    tokenizer=None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    steps = make_default_policy_processor_steps(config, dataset_stats)
    steps.normalize.normalize_observation_keys = set(NORMALIZED_OBSERVATION_KEYS)
    check_step = GSTVLAObservationCheckStep(
        cameras=config.camera_names,
        state_dim=config.input_features[OBS_STATE].shape[0] if OBS_STATE in config.input_features else None,
    )
    text_step = GSTVLATextProcessorStep.from_tokenizer(
        tokenizer if tokenizer is not None else build_tokenizer(config.reasoning), reasoning=config.reasoning
    )
    input_steps = [
        steps.rename_observations,
        steps.add_batch_dim,
        check_step,
        *camera_steps(config),
        text_step,
        steps.to_device,
        steps.normalize,
    ]
    output_steps = [steps.unnormalize, steps.to_cpu]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)


def check_processor_file(path: Path) -> None:
    """A saved pipeline may name only registered steps of LeRobot or of this package.

    LeRobot builds each step of a ``policy_*processor.json`` from its ``registry_name`` or, failing
    that, by importing the ``class`` path it names, before any type check; a checkpoint from an
    unreviewed source could so run code of its author's choosing (LeRobot issue #4219). Every GST-VLA
    step is registered, so a GST-VLA checkpoint never needs an import path: one that has one, or names
    a step nobody registered, is refused before anything is constructed.
    """
    try:
        entries = json.loads(path.read_text())["steps"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(
            f"{path}: not a readable processor pipeline file ({err}); re-save the checkpoint"
        ) from err
    for i, entry in enumerate(entries):
        name = entry.get("registry_name") if isinstance(entry, dict) else None
        if name is None:
            raise ValueError(
                f"{path}: step {i} names no registered step (import path {entry.get('class')!r} "
                f"if any); GST-VLA checkpoints contain registered steps only: refusing to import it"
            )
        try:
            cls = ProcessorStepRegistry.get(name)
        except KeyError as err:
            raise ValueError(f"{path}: step {i} {name!r} is not a registered processor step") from err
        if not cls.__module__.startswith(("lerobot.", "lerobot_gstvla.")):
            raise ValueError(
                f"{path}: step {i} {name!r} is registered by {cls.__module__}, neither LeRobot nor "
                f"GST-VLA; refusing it"
            )
        legacy = (
            sorted(set(entry.get("config", {})) & set(LEGACY_TEXT_FIELDS))
            if name == "gstvla_text_processor"
            else []
        )
        if legacy:
            raise ValueError(
                f"{path}: step {i} {name!r} holds {legacy}, the text settings of GST-VLA checkpoints saved "
                f"before the step stored the policy's reasoning config; replace them by "
                f'"reasoning": <the "reasoning" section of config.json> (its max_cot_tokens and '
                f"thoughts are what the step used), or save the processors again"
            )


def make_gstvla_pre_post_processors_from_pretrained(
    config: GSTVLAConfig,
    pretrained_path: str | Path,
    *,
    revision: str | None = None,
    preprocessor_overrides: dict[str, Any] | None = None,
    postprocessor_overrides: dict[str, Any] | None = None,
    preprocessor_config_filename: str = "policy_preprocessor.json",
    postprocessor_config_filename: str = "policy_postprocessor.json",
    **_,
):
    """LeRobot's hook for loading this policy's saved processors (``make_pre_post_processors`` with a
    pretrained path, as ``lerobot-eval`` and ``lerobot-train --policy.path`` call it): each pipeline file
    is checked by :func:`check_processor_file` first, then loaded with remote code refused."""
    from lerobot.processor import load_pretrained_policy_processors

    for filename in (preprocessor_config_filename, postprocessor_config_filename):
        local = Path(pretrained_path) / filename
        if not local.is_file():
            from huggingface_hub import hf_hub_download

            try:
                local = Path(hf_hub_download(str(pretrained_path), filename, revision=revision))
            except Exception as err:  # noqa: BLE001  (offline, missing repo or file: name it)
                raise FileNotFoundError(
                    f"{filename} of {pretrained_path}: not a local file and not downloadable "
                    f"({type(err).__name__}: {err})"
                ) from err
        check_processor_file(local)
    pre, post = load_pretrained_policy_processors(
        pretrained_path,
        revision=revision,
        preprocessor_overrides=preprocessor_overrides,
        postprocessor_overrides=postprocessor_overrides,
        preprocessor_config_filename=preprocessor_config_filename,
        postprocessor_config_filename=postprocessor_config_filename,
        trust_remote_code=False,
    )
    check_normaliser_stats(config, pre, post, pretrained_path)
    return pre, post


def check_normaliser_stats(config: GSTVLAConfig, pre, post, where) -> None:
    """The saved state and action statistics fit the policy's features and are finite (else the first
    inference would fail inside the normaliser, or act on NaN)."""
    from lerobot.processor import NormalizerProcessorStep, UnnormalizerProcessorStep

    features = {**config.input_features, **config.output_features}
    for pipeline in (pre, post):
        for i, step in enumerate(pipeline.steps):
            if not isinstance(step, (NormalizerProcessorStep, UnnormalizerProcessorStep)):
                continue
            file = f"{pipeline.name}_step_{i}_{step.__class__.__name__}"
            for fname in (
                Path(where).glob(f"{pipeline.name}_step_{i}_*.safetensors") if Path(where).is_dir() else []
            ):
                file = fname.name
            for key, stats in (step.stats or {}).items():
                if key not in features or key not in (*NORMALIZED_OBSERVATION_KEYS, "action"):
                    continue  # only state and action are normalised
                shape = tuple(features[key].shape)
                for name, value in stats.items():
                    value = torch.as_tensor(value)
                    if name == "count":
                        continue
                    if tuple(value.shape) != shape:
                        raise ValueError(
                            f"{file}: {key} statistic {name!r} has shape {tuple(value.shape)}, the "
                            f"policy's is {shape}: statistics of another dataset; re-save the checkpoint"
                        )
                    if not torch.isfinite(value).all():
                        raise ValueError(
                            f"{file}: {key} statistic {name!r} is not finite; recompute the dataset stats"
                        )
