"""Writes ``policies_config/``: ready ``lerobot-train --config_path`` files.

- ``{paper,tiny}_stage1.json``: a fresh stage-1 run (policy + training settings).
- ``{paper,tiny}_stage{2,3}.json``: training settings only; the policy comes from the previous
  stage's checkpoint: ``--policy.path=<stage N-1>/checkpoints/last/pretrained_model --policy.stage=N``.
- ``ablation_<row>.json``: the paper preset's stage 1 with one ablation switch of Tables IV-VII
  (the switch is kept in the checkpoint, so stages 2-3 follow with --policy.path as usual);
  ``ablation_no_stage1.json`` starts at stage 2 from scratch. The "no stage 3" row is stages 1-2 only.

Batch sizes are per process (LeRobot has no gradient accumulation): the paper's 256 / 128 / 64 on
8 GPUs are 32 / 16 / 8 per GPU with ``accelerate launch --multi_gpu --num_processes=8``.

    python -m lerobot_gstvla.tools.policy_configs [--check]
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import draccus
from lerobot.configs.policies import PreTrainedConfig

from lerobot_gstvla.model.presets import STAGE_SCHEDULES
from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig

OUT = Path(__file__).resolve().parents[3] / "policies_config"
PAPER_STAGES, TINY_STAGES = STAGE_SCHEDULES["paper"], STAGE_SCHEDULES["tiny"]  # steps, batch per process
TRAIN_COMMON = {
    "dataset": {"repo_id": "local/gstvla_fetch"},  # LeRobot decodes depth to mm; the policy reads the unit
    "trackio": {"enable": False},
}


def _policy(cfg: GSTVLAConfig) -> dict:
    cfg.push_to_hub = False
    encoded = json.loads(json.dumps(draccus.encode(cfg, PreTrainedConfig)))
    encoded["device"] = None  # chosen on the machine that trains (cuda, mps or cpu)
    return encoded


def ablations() -> dict[str, GSTVLAConfig]:
    """Paper-preset stage-1 configs, one per ablation row of Tables IV-VII."""
    p = GSTVLAConfig.paper()
    rows = {
        "pe_learned2d": {"gst": replace(p.gst, position_encoding="learned2d")},
        "pool_average": {"gst": replace(p.gst, pooling="average")},
        "alpha_one": {"gst": replace(p.gst, learn_opacity=False)},
        "mu_zero": {"gst": replace(p.gst, learn_offset=False)},
        "isotropic": {"gst": replace(p.gst, isotropic=True)},
        "ng_64": {"gst": replace(p.gst, num_queries=64)},
        "ng_256": {"gst": replace(p.gst, num_queries=256)},
        "tokens_dense_depth": {"gst": replace(p.gst, token_type="dense_depth")},
        "tokens_surface_normal": {"gst": replace(p.gst, token_type="surface_normal")},
        "tokens_point": {"gst": replace(p.gst, token_type="point")},
        "no_dacot": {"reasoning": replace(p.reasoning, use_cot=False)},
        "dense_ffn": {"expert": replace(p.expert, use_moe=False)},
        "no_action_stream": {"expert": replace(p.expert, use_action_stream=False)},
        "no_stage1": {"stage": 2},
    }
    for thought in ("c1", "c2", "c3", "c4"):
        kept = tuple(t for t in p.reasoning.thoughts if t != thought)
        rows[f"no_{thought}"] = {"reasoning": replace(p.reasoning, thoughts=kept)}
    return {name: GSTVLAConfig.paper(**kw) for name, kw in rows.items()}


def files() -> dict[str, dict]:
    out = {}
    for preset, stages, make in (
        ("paper", PAPER_STAGES, GSTVLAConfig.paper),
        ("tiny", TINY_STAGES, GSTVLAConfig.tiny_training),  # the fastest measured CPU path
    ):
        for stage, (steps, batch) in stages.items():
            train = {**TRAIN_COMMON, "steps": steps, "batch_size": batch, "save_freq": steps, "log_freq": 50}
            if stage == 1:
                train["policy"] = _policy(make(stage=1))
            out[f"{preset}_stage{stage}.json"] = train
    for name, cfg in ablations().items():
        s, b = PAPER_STAGES[cfg.stage]
        out[f"ablation_{name}.json"] = {
            **TRAIN_COMMON,
            "steps": s,
            "batch_size": b,
            "save_freq": s,
            "log_freq": 50,
            "policy": _policy(cfg),
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--check", action="store_true", help="fail if the files differ from what would be written"
    )
    args = parser.parse_args()
    stale = []
    for name, content in files().items():
        text = json.dumps(content, indent=2) + "\n"
        path = OUT / name
        if args.check:
            if not path.exists() or path.read_text() != text:
                stale.append(name)
        else:
            OUT.mkdir(exist_ok=True)
            path.write_text(text)
    if stale:
        sys.exit(f"stale policies_config files {stale}: run python -m lerobot_gstvla.tools.policy_configs")


if __name__ == "__main__":
    main()
