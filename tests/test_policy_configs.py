"""policies_config/: up to date with the config classes, and every file parses as a lerobot-train config."""

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import draccus
import pytest
from lerobot.configs.train import TrainPipelineConfig

import lerobot_policy_gstvla  # noqa: F401
from lerobot_gstvla.model.presets import PAPER_DECODE, TINY_DECODE
from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig

CONFIGS = Path(__file__).resolve().parents[1] / "policies_config"


def test_files_match_the_generator():
    proc = subprocess.run(
        [sys.executable, "-m", "lerobot_gstvla.tools.policy_configs", "--check"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.json")), ids=lambda p: p.name)
def test_each_file_parses_as_a_train_config(path):
    cfg = draccus.parse(TrainPipelineConfig, config_path=path, args=["--dataset.repo_id=local/x"])
    assert cfg.dataset.depth_output_unit == "mm" and cfg.steps > 0 and cfg.batch_size > 0  # LeRobot's default
    assert cfg.policy is None or cfg.policy.depth_unit == "auto"
    if "_stage2" in path.name or "_stage3" in path.name:
        assert cfg.policy is None  # stages 2 and 3 take the policy from --policy.path
    else:
        assert isinstance(cfg.policy, GSTVLAConfig) and cfg.policy.push_to_hub is False


def test_ablation_files_switch_exactly_what_their_name_says():
    def parse(name):
        return draccus.parse(
            TrainPipelineConfig,
            config_path=CONFIGS / f"ablation_{name}.json",
            args=["--dataset.repo_id=local/x"],
        ).policy

    assert parse("ng_64").gst.num_queries == 64 and parse("ng_256").gst.num_queries == 256
    assert parse("no_dacot").reasoning.use_cot is False
    assert parse("no_c2").reasoning.thoughts == ("c1", "c3", "c4")
    assert parse("alpha_one").gst.learn_opacity is False and parse("mu_zero").gst.learn_offset is False
    assert parse("tokens_dense_depth").gst.token_type == "dense_depth"
    assert parse("dense_ffn").expert.use_moe is False and parse("no_stage1").stage == 2
    paper = parse("isotropic")
    assert (
        paper.gst.isotropic
        and paper.gst.num_queries == 128
        and paper.encoder.semantic_name == "google/siglip-so400m-patch14-224"
    )


def test_decode_is_set_per_preset_by_measurement():
    """docs/speed.md §2: the lean step is measured faster on the tiny preset (CPU) only, so the tiny files
    decode with it and the paper preset's files (stage 1 and every ablation) with the LM's own forward."""

    def decode(path):
        cfg = draccus.parse(TrainPipelineConfig, config_path=path, args=["--dataset.repo_id=local/x"])
        return cfg.policy.reasoning.decode

    assert (PAPER_DECODE, TINY_DECODE) == ("transformers", "lean")
    assert decode(CONFIGS / "tiny_stage1.json") == "lean"
    assert decode(CONFIGS / "paper_stage1.json") == "transformers"
    assert {decode(p) for p in CONFIGS.glob("ablation_*.json")} == {"transformers"}
    # the paper preset is the config defaults but for what the preset sets
    paper, defaults = GSTVLAConfig.paper(), GSTVLAConfig()
    assert paper.reasoning.decode == "transformers" and GSTVLAConfig.tiny().reasoning.decode == "lean"
    assert paper.sections() == {**defaults.sections(), "reasoning": paper.reasoning}
    assert paper.reasoning == replace(defaults.reasoning, decode="transformers")
