"""The GST-VLA model card of a Hub push: the card's text (pure functions, no maths, no Hub calls) and the
wrapper of LeRobot's card function that gives a ``gstvla`` config this card.

LeRobot 0.7.1 renders every pushed card with the free function
``lerobot.common.train_utils.generate_model_card(model_cfg, cfg, dataset_meta)`` (the policy method of
earlier versions is gone); importing :mod:`lerobot_gstvla.policy.modeling_gstvla` wraps it so a ``gstvla`` config gets
this card. The card keeps LeRobot's metadata header as LeRobot sets it (license, tags, library_name,
pipeline_tag, datasets, base_model) and replaces the body with GST-VLA's: what the policy is, its preset
and backbones, the stage it was trained in, the data, camera and K, the features, how to run it, the
measured numbers when a caller gives them, and the paper's citation.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from lerobot_gstvla.keys import CameraKeys
from lerobot_gstvla.model.config import EncoderConfig, ReasoningConfig
from lerobot_gstvla.policy.configuration_gstvla import POLICY_TYPE

PAPER_TITLE = "GST-VLA: Structured Gaussian Spatial Tokens for 3D Depth-Aware Vision-Language-Action Models"
PAPER_ARXIV = "2603.09079"  # docs/method.md
CITATION = f"""@article{{gstvla2026,
    title = {{{PAPER_TITLE}}},
    author = {{Sarowar and Tariq and Kim}},
    journal = {{arXiv preprint arXiv:{PAPER_ARXIV}}},
    year = {{2026}}
}}"""

SUMMARY = (
    "GST-VLA is a depth-aware vision-language-action policy. A frozen image encoder's patch features and "
    "metric depth become 3D Gaussian tokens (mean, anisotropic scale, opacity, 3D Fourier position), "
    "pooled by learned queries and fed to a language model adapted with LoRA. The model writes a "
    "depth-aware chain of thought (DA-CoT: target centroid, grasp contact, metric relations, SE(3) "
    "waypoints) while every block cross-attends to the raw Gaussian tokens, and a mixture-of-experts "
    "flow-matching action expert decodes action chunks."
)

STAGES = {
    1: "stage 1: Gaussian tokenizer and action expert (LM frozen, no CoT loss)",
    2: "stage 2: + LoRA on the LM, DA-CoT cross-attention and the CoT loss",
    3: "stage 3: every module that is not a frozen encoder",
}


def preset_name(model_cfg: Any) -> str:
    """``paper`` (the paper's backbones by name), ``tiny`` (the offline CPU preset's backbones) or ``custom``."""
    enc, reasoning = model_cfg.encoder, model_cfg.reasoning
    if enc.semantic == "efficientnet_lite0" and reasoning.lm_config is not None:
        return "tiny"
    if enc.semantic_name == EncoderConfig.semantic_name and reasoning.lm_name == ReasoningConfig.lm_name:
        return "paper" if reasoning.lm_config is None else "custom"
    return "custom"


def semantic_encoder(model_cfg: Any) -> str:
    enc = model_cfg.encoder
    if enc.semantic == "efficientnet_lite0":
        name = "efficientnet_lite0 (timm, ImageNet weights)"
    else:
        name = f"`{enc.semantic_name}`" if enc.semantic_name else enc.semantic
    return name + (" (random weights)" if enc.semantic_random_init else ", frozen")


def language_model(model_cfg: Any) -> str:
    lm_config = model_cfg.reasoning.lm_config
    if lm_config is not None:
        blocks = lm_config.get("num_hidden_layers", "?")
        kind = lm_config.get("model_type", "transformer")
        width = lm_config.get("hidden_size")
        return f"random-weight {blocks}-block LM ({kind}" + (f", width {width})" if width else ")")
    return f"`{model_cfg.reasoning.lm_name}`"


def depth_source(model_cfg: Any) -> str:
    enc = model_cfg.encoder
    if enc.depth_source == "expert":
        return f"monocular metric depth expert `{enc.depth_name}`, frozen"
    return "metric depth from the observation (RGB-D camera or simulator)"


def camera_and_k(model_cfg: Any) -> tuple[str | None, str]:
    """The camera the model reads and where its pinhole K comes from."""
    try:
        cam = model_cfg.camera_name
    except ValueError:
        return None, "not known (no single RGB camera among the input features)"
    if CameraKeys(cam).intrinsics in (model_cfg.input_features or {}):
        return cam, f"per frame, from the observation `{CameraKeys(cam).intrinsics}`"
    if cam in (model_cfg.intrinsics or {}):
        return cam, f"stored in the checkpoint (`config.intrinsics['{cam}']` = `{model_cfg.intrinsics[cam]}`)"
    return cam, "not stored: give `--policy.intrinsics` or an `observation.intrinsics.<camera>` feature"


def _features(title: str, features: Mapping[str, Any] | None) -> list[str]:
    if not features:
        return []
    rows = [f"**{title}**", "", "| Feature | Type | Shape |", "| --- | --- | --- |"]
    for name, f in features.items():
        rows.append(f"| `{name}` | {getattr(f.type, 'value', f.type)} | `{tuple(f.shape)}` |")
    return [*rows, ""]


def card_body(
    model_cfg: Any,
    train_cfg: Any | None = None,
    dataset_meta: Any | None = None,
    results: Mapping[str, Any] | None = None,
) -> str:
    """The Markdown below the metadata header. ``train_cfg`` is LeRobot's TrainPipelineConfig (what
    ``publish_trained_model`` receives; its ``train_config.json`` is pushed beside the card), or None;
    ``results`` are measured numbers given by the caller, as "metric -> value" (no section without them)."""
    repo = model_cfg.repo_id or "<hf_user>/<policy_repo_id>"
    stage = model_cfg.stage
    steps = getattr(train_cfg, "steps", None)
    dataset_id = getattr(getattr(train_cfg, "dataset", None), "repo_id", None) or getattr(
        dataset_meta, "repo_id", None
    )
    cam, k_source = camera_and_k(model_cfg)
    lines = [
        f"# GST-VLA (`gstvla`): {repo}",
        "",
        SUMMARY,
        "",
        f"Paper: [{PAPER_TITLE}](https://arxiv.org/abs/{PAPER_ARXIV}).",
        "",
        "## Model",
        "",
        f"- **Preset:** {preset_name(model_cfg)}",
        f"- **Semantic encoder:** {semantic_encoder(model_cfg)}",
        f"- **Language model:** {language_model(model_cfg)}",
        f"- **Depth:** {depth_source(model_cfg)}",
        f"- **Gaussian tokens:** {model_cfg.gst.num_queries} pooled queries",
        f"- **Training stage:** {STAGES.get(stage, stage)}",
    ]
    if steps is not None:
        lines.append(f"- **Steps in this stage:** {steps} (batch size {train_cfg.batch_size})")
    lines.append(f"- **License:** {model_cfg.license or 'not given'}")
    lines += ["", "## Data", ""]
    lines.append(f"- **Dataset:** `{dataset_id}`" if dataset_id else "- **Dataset:** not given")
    if dataset_meta is not None:
        lines.append(
            f"- **Episodes / frames / fps:** {dataset_meta.total_episodes} / "
            f"{dataset_meta.total_frames} / {dataset_meta.fps}"
        )
    lines += [
        f"- **Camera:** `{cam}`" if cam else "- **Camera:** not known",
        f"- **Intrinsics K:** {k_source}",
    ]
    features = [
        *_features("Inputs", model_cfg.input_features),
        *_features("Outputs", model_cfg.output_features),
    ]
    if features:
        lines += ["", "## Inputs & outputs", "", *features]
    lines += [
        "",
        "## How to use",
        "",
        "Install the plugin (`pip install lerobot_policy_gstvla`); LeRobot then finds `gstvla` by itself.",
        "",
        "```bash",
        f"lerobot-eval --policy.path={repo} --env.type=gstvla_fetch --eval.n_episodes=10",
        f"lerobot-rollout --strategy.type=base --policy.path={repo} --robot.type=<robot> --task=<task>",
        "```",
        "",
        "```python",
        "from lerobot_gstvla.policy.modeling_gstvla import GSTVLAPolicy",
        "",
        f'policy = GSTVLAPolicy.from_pretrained("{repo}")',
        "```",
    ]
    if results:
        lines += ["", "## Measured results", "", "| Metric | Value |", "| --- | --- |"]
        lines += [f"| {name} | {value} |" for name, value in results.items()]
    lines += ["", "## Citation", "", "```bibtex", CITATION, "```", ""]
    return "\n".join(lines)


def card_text(card_data_yaml: str, body: str) -> str:
    """The README: LeRobot's metadata header (``ModelCardData.to_yaml()``) then the body."""
    return f"---\n{card_data_yaml}\n---\n\n{body}"


# ---- LeRobot's card function, wrapped for gstvla configs ----------------------------------------------


def gstvla_model_card(model_cfg, cfg=None, dataset_meta=None, results=None):
    """GST-VLA's Hub card: LeRobot's own card for its metadata header (license, tags, library_name,
    pipeline_tag, datasets, base_model, exactly as LeRobot sets them), GST-VLA's text
    (:mod:`lerobot_gstvla.policy.model_card`) as the body. ``results``: measured numbers, metric -> value."""
    from huggingface_hub import ModelCard
    from lerobot.common import train_utils

    base = getattr(train_utils.generate_model_card, "lerobot_generate_model_card", None)
    base = base or train_utils.generate_model_card
    header = base(model_cfg, cfg=cfg, dataset_meta=dataset_meta).data
    return ModelCard(card_text(header.to_yaml(), card_body(model_cfg, cfg, dataset_meta, results)))


def install_model_card_hook() -> None:
    """LeRobot 0.7.1 has no per-policy card method: ``publish_trained_model`` (what ``lerobot-train
    --policy.push_to_hub`` and the deprecated ``push_model_to_hub`` call) and ``lerobot-convert-dcp``
    render the card with the free function ``lerobot.common.train_utils.generate_model_card``, looked
    up at call time. Wrap it once so a ``gstvla`` config gets GST-VLA's card; every other policy keeps
    LeRobot's card unchanged."""
    from lerobot.common import train_utils

    lerobot_card = train_utils.generate_model_card
    if getattr(lerobot_card, "lerobot_generate_model_card", None) is not None:
        return  # installed already

    def generate_model_card(model_cfg, cfg=None, dataset_meta=None):
        if getattr(model_cfg, "type", None) == POLICY_TYPE:
            return gstvla_model_card(model_cfg, cfg=cfg, dataset_meta=dataset_meta)
        return lerobot_card(model_cfg, cfg=cfg, dataset_meta=dataset_meta)

    generate_model_card.__doc__ = lerobot_card.__doc__
    generate_model_card.lerobot_generate_model_card = lerobot_card
    train_utils.generate_model_card = generate_model_card
