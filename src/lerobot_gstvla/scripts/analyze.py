"""``gstvla-analyze``: where a checkpoint's Gaussian tokens put their pooling attention, their opacities,
and how well the Gaussian field renders the depth.

    gstvla-analyze --policy.path=<run>/checkpoints/last/pretrained_model \\
        --dataset.repo_id=local/fetch --dataset.root=DIR [--frames=64] [--out=outputs/analysis] \\
        [--attention=false]

The depth errors (AbsRel, delta < 1.25 of the rendered depth) are taken on every analysed frame of any
dataset with depth, RGB-D scenes included. The attention analysis (on by default) needs the simulator's segmentation of the policy's camera (``sim.segmentation.<cam>``, as
``gstvla-record`` writes it) and the names of its ids (recorded in that feature, or ``--labels``). Frames
are taken evenly over the dataset; those whose instruction names no segmented object (reach) are
skipped from it. Writes ``analysis.json``, ``analysis.md`` and ``analysis.png`` (the measured shares beside the
paper's ranges, opacity histograms) to ``--out``; the method is in :mod:`lerobot_gstvla.analysis.attention`.
"""

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from lerobot.configs import parser
from tqdm import tqdm

import lerobot_policy_gstvla  # noqa: F401  (registers the policy config)
from lerobot_gstvla.analysis.attention import (
    NULL_OPACITY,
    AttentionStats,
    DepthStats,
    patch_surfaces,
    shares_figure,
)
from lerobot_gstvla.analysis.tables import format_table
from lerobot_gstvla.data.annotation.locators import SegmentationLocator, parse_instruction
from lerobot_gstvla.keys import CameraKeys
from lerobot_gstvla.scripts.cli_args import CheckpointArg, LocalDatasetArg


@dataclass
class AnalyzeConfig(CheckpointArg):
    dataset: LocalDatasetArg = field(default_factory=LocalDatasetArg)
    frames: int = 64  # frames analysed, evenly spaced over the dataset
    labels: list[str] | None = None  # names of segmentation ids 1..n; None = those recorded in the dataset
    out: str = "outputs/analysis"
    device: str = "cpu"
    attention: bool = True  # the pooling-attention analysis (needs segmentation); false: depth errors only

    def validate(self) -> None:
        self.require_checkpoint()
        if self.frames < 1:
            raise ValueError(f"--frames={self.frames} must be >= 1")


def analyze(cfg: AnalyzeConfig) -> tuple[list[dict], Path]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    cfg.validate()
    from lerobot_gstvla.model.render import depth_render_loss
    from lerobot_gstvla.policy.modeling_gstvla import GSTVLAPolicy
    from lerobot_gstvla.policy.processor_gstvla import camera_inputs

    policy = GSTVLAPolicy.from_pretrained(cfg.policy.pretrained_path, config=cfg.policy).to(cfg.device).eval()
    pc = policy.config
    keys = CameraKeys(pc.camera_name)
    ds = LeRobotDataset(cfg.dataset.repo_id, root=cfg.dataset.root, depth_output_unit="m")
    locator = None
    if cfg.attention:
        if keys.segmentation not in ds.meta.features:
            raise KeyError(
                f"{keys.segmentation} is not in the dataset: record it with gstvla-record --segmentation=true, "
                "or give --attention=false for the depth errors only"
            )
        labels = cfg.labels or (ds.meta.features[keys.segmentation].get("info") or {}).get("labels")
        if labels is None:
            raise ValueError(
                f"{keys.segmentation} has no recorded object names: give --labels='[\"red cube\", ...]'"
            )
        locator = SegmentationLocator(labels)
    size, patch = pc.encoder.image_size, policy.model.semantic_encoder.patch_size
    render = replace(pc.render, num_rays=None)  # every pixel of L_depth's target resolution
    stats, depth_stats, skipped = AttentionStats(), DepthStats(), 0
    for i in tqdm(
        np.linspace(0, len(ds) - 1, cfg.frames).round().astype(int), desc="gstvla-analyze", unit="frame"
    ):
        frame = ds[int(i)]
        # the camera steps of the policy's preprocessor: RGB, depth and K at the model's resolution
        obs = {k: v.to(cfg.device) for k, v in camera_inputs(pc, frame).items()}
        with torch.no_grad():
            p = policy.perceive(obs)
            g = p.gst
            if g.field is None:
                raise ValueError(
                    "the checkpoint's tokens carry no Gaussian field (an ablation): nothing to analyse"
                )
            _, out = depth_render_loss(g.field, p.depth, p.intrinsics, render)
        for v in range(p.views):  # the depth errors of every camera's Gaussians in its own frame
            depth_stats.add(out["rendered"][v].cpu(), out["target"][v].cpu(), out["valid"][v].cpu())
        if locator is None:
            continue
        target, _ = parse_instruction(frame["task"])
        index = None if target is None else locator.object_index(target, frame["task"])
        if index is None:
            skipped += 1
            continue
        if g.pool_attention is None:
            raise ValueError(
                "the checkpoint has no attention pooling over Gaussians (an ablation): give --attention=false"
            )
        surface = patch_surfaces(frame[keys.segmentation], index + 1, size, patch)
        n = g.field.valid.shape[1]  # the reference camera's patches: the first n tokens
        stats.add(
            g.pool_attention[0, :, :n].cpu(),
            g.field.opacities[0].cpu(),
            (g.field.valid[0] & g.raw_mask[0, :n]).cpu(),
            surface,
        )
    if locator is not None and not stats.object_patches:
        raise ValueError(f"none of the {cfg.frames} frames names a segmented object: nothing to analyse")
    rows = (stats.table() if locator is not None else []) + depth_stats.table()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "analysis.json").write_text(
        json.dumps(
            {
                "rows": rows,
                "frames": len(depth_stats.abs_rel),
                "attention_frames": len(stats.object_patches),
                "skipped_frames": skipped,
                "checkpoint": str(cfg.policy.pretrained_path),
                "dataset": cfg.dataset.root or cfg.dataset.repo_id,
            },
            indent=2,
        )
    )
    table = format_table(
        rows,
        columns={k: k for k in ("quantity", "mean", "std", "median", f"below {NULL_OPACITY}", "paper", "n")},
    )
    (out / "analysis.md").write_text(table + "\n")
    print(table)
    if locator is not None:
        shares_figure(stats, out / "analysis.png")
        print(
            f"{len(stats.object_patches)} frames for the attention ({skipped} without a segmented target "
            f"skipped); median object patches per frame {int(np.median(stats.object_patches))}"
        )
    print(f"depth errors on {len(depth_stats.abs_rel)} frames; wrote {out}")
    return rows, out


@parser.wrap()
def main_config(cfg: AnalyzeConfig):
    return analyze(cfg)


def main():
    from lerobot.utils.utils import init_logging

    init_logging()
    main_config()


if __name__ == "__main__":
    main()
