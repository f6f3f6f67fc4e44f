"""Is the task object's position readable from one frame's Gaussian tokens?
(``python -m lerobot_gstvla.experiments.probe``)

    python -m lerobot_gstvla.experiments.probe --policy.path=<run>/checkpoints/last/pretrained_model \\
        --train.repo_id=local/starts --train.root=DIR --heldout.repo_id=local/starts_heldout \\
        --heldout.root=DIR [--frames='[48,96,0]'] [--reset_only=true] [--out=outputs/probe.json]

The checkpoint's frozen encoder and GST turn each frame (with ``--reset_only``, the first frame of each
episode, where the gripper is at its start pose and the scene alone shows the object) into its raw Gaussian
tokens. Two small probes learn the annotated DA-CoT centroid c1 (``observation.dacot``, gstvla-annotate)
from them on the training frames and are scored on the held-out frames, median distance in cm:

- soft-argmax: a score per token, the answer the score-weighted mean of the Gaussians' means plus a
  bounded offset, so it can only point at where the tokens' Gaussians are;
- attention pool: one learned query attends over the tokens, an MLP maps the result to xyz.

Beside them, the error of always answering the training frames' mean c1. One table row per entry of
``--frames`` (the first N training frames; 0 = all), and with ``--policy_cot`` (on by default) the policy's
own DA-CoT generated on the same held-out frames. When the probes find the object on unseen scenes and the
policy's DA-CoT does not, the position is in the tokens and what fails is the policy reading it out
(docs/experiments.md, "What limits control: the first step").
"""

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from lerobot.configs import parser
from torch import Tensor, nn
from tqdm import tqdm

import lerobot_policy_gstvla  # noqa: F401  (registers the policy config)
from lerobot_gstvla.analysis.tables import format_table
from lerobot_gstvla.dacot.schema import SLICES, DaCoT, median_errors, parse, thought_errors
from lerobot_gstvla.keys import OBS_DACOT, OBS_DACOT_VALID
from lerobot_gstvla.scripts.cli_args import CheckpointArg, LocalDatasetArg

MAX_OFFSET_M = 0.05  # the soft-argmax's correction of the weighted Gaussian mean


@dataclass
class ProbeConfig(CheckpointArg):
    train: LocalDatasetArg = field(default_factory=LocalDatasetArg)
    heldout: LocalDatasetArg = field(default_factory=LocalDatasetArg)
    frames: list[int] = field(default_factory=lambda: [0])  # training frames of each row; 0 = all
    reset_only: bool = True  # the first frame of each episode only
    steps: int = 3000
    batch_size: int = 64
    lr: float = 1e-3
    seed: int = 0
    # also the policy's own DA-CoT on the held-out frames: its generated c1 against the annotation
    policy_cot: bool = True
    out: str | None = None  # JSON of the table

    def validate(self) -> None:
        self.require_checkpoint()
        if self.train.root is None or self.heldout.root is None:
            raise ValueError("give both datasets: --train.root=DIR and --heldout.root=DIR (annotated)")
        if not self.frames or min(self.frames) < 0:
            raise ValueError(f"--frames={self.frames} must list frame counts >= 0 (0 = all)")
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError(f"--steps={self.steps} and --batch_size={self.batch_size} must be >= 1")


def probed_frames(ds, reset_only: bool) -> list[int]:
    """Dataset indices of the probed frames: those with a valid c1, the first of each episode only with
    ``reset_only`` (elsewhere the object is not seen, or hidden by the gripper)."""
    if OBS_DACOT not in ds.meta.features:
        raise KeyError(f"{OBS_DACOT} is not in {ds.root}: annotate it with gstvla-annotate")
    frame_index = np.asarray(ds.hf_dataset["frame_index"]).reshape(-1)
    valid = np.stack([np.asarray(v) for v in ds.hf_dataset[OBS_DACOT_VALID]])[:, SLICES["centroid"]].all(-1)
    keep = valid & (frame_index == 0) if reset_only else valid
    if not keep.any():
        raise ValueError(f"no frame of {ds.root} has a valid c1 ({OBS_DACOT_VALID}): nothing to probe")
    return np.flatnonzero(keep).tolist()


class Tokens(NamedTuple):
    tokens: Tensor  # (F, N, d) raw Gaussian tokens
    mask: Tensor  # (F, N) valid tokens
    means: Tensor  # (F, N, 3) Gaussian means, camera frame (m)
    c1: Tensor  # (F, 3) annotated centroid, camera frame (m)

    def head(self, n: int) -> "Tokens":
        return Tokens(*(t[:n] for t in self)) if n else self


def frame_tokens(policy, ds, indices: list[int]) -> Tokens:
    """The raw tokens, their Gaussians' means and the annotated c1 of these frames."""
    from lerobot_gstvla.policy.processor_gstvla import camera_inputs

    rows = []
    for i in tqdm(indices, desc=f"tokens of {Path(ds.root).name}", unit="frame"):
        frame = ds[i]
        g = policy.perceive(camera_inputs(policy.config, frame)).gst  # the dataset is read in metres
        if g.field is None:
            raise ValueError(
                "the checkpoint's tokens carry no Gaussian field (an ablation): nothing to probe"
            )
        # every camera's tokens, and their centroids in the reference (DA-CoT) frame
        rows.append((g.raw_tokens[0], g.raw_mask[0], g.positions[0], frame[OBS_DACOT][SLICES["centroid"]]))
    tokens, mask, means, c1 = (torch.stack(column) for column in zip(*rows, strict=True))
    return Tokens(tokens.float(), mask.bool(), means.float(), c1.float())


def policy_c1_cm(policy, pre, ds, indices: list[int]) -> dict:
    """The policy's own DA-CoT on these frames (as at inference: its preprocessor, greedy generation):
    the median distance of its generated c1 to the annotated one, and how many chains gave a c1 back."""
    rows = []
    for i in tqdm(indices, desc="policy DA-CoT", unit="frame"):
        frame = ds[i]
        policy.reset()
        policy.predict_action_chunk(pre(dict(frame.items())))
        truth = DaCoT.from_vector(frame[OBS_DACOT].numpy(), frame[OBS_DACOT_VALID].numpy())
        rows.append(thought_errors(parse(policy.last_cot[0]).record, truth))
    med = median_errors(rows)  # over the chains that gave a c1 back
    return {"c1 (cm)": med["median_c1_cm"] if med["n_c1_cm"] else None, "parsed": med["n_c1_cm"]}


class SoftArgmaxProbe(nn.Module):
    """Points at tokens: sum_i softmax(score_i) (mu_i + m tanh(offset_i))."""

    def __init__(self, dim: int, hidden: int = 128):
        super().__init__()
        self.score = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, 1))
        self.offset = nn.Linear(dim, 3)

    def forward(self, x: Tokens) -> Tensor:
        w = self.score(x.tokens).squeeze(-1).masked_fill(~x.mask, float("-inf")).softmax(-1)
        return (w[..., None] * (x.means + MAX_OFFSET_M * torch.tanh(self.offset(x.tokens)))).sum(1)


class AttentionPoolProbe(nn.Module):
    """One learned query attends over the tokens; an MLP maps it to xyz around the training mean."""

    def __init__(self, dim: int, center: Tensor, hidden: int = 128, heads: int = 4):
        super().__init__()
        self.query = nn.Parameter(torch.randn(1, 1, dim) * 0.02)
        self.attend = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.head = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, 3))
        self.register_buffer("center", center.clone())

    def forward(self, x: Tokens) -> Tensor:
        pooled, _ = self.attend(
            self.query.expand(len(x.tokens), -1, -1), x.tokens, x.tokens, key_padding_mask=~x.mask
        )
        return self.center + self.head(pooled[:, 0])


PROBES = ("soft-argmax", "attention pool")


def make_probe(name: str, dim: int, center: Tensor) -> nn.Module:
    return SoftArgmaxProbe(dim) if name == "soft-argmax" else AttentionPoolProbe(dim, center)


def median_cm(pred: Tensor, c1: Tensor) -> float:
    return float(np.median((pred - c1).norm(dim=-1).numpy())) * 100  # numpy's: the middle two averaged


def fit(probe: nn.Module, train: Tokens, steps: int, batch_size: int, lr: float, seed: int) -> nn.Module:
    """AdamW on the mean distance to c1 over random batches of the training frames."""
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(probe.parameters(), lr=lr, weight_decay=0.01)
    for _ in range(steps):
        i = torch.randint(0, len(train.c1), (batch_size,), generator=g)
        batch = Tokens(*(t[i] for t in train))
        loss = (probe(batch) - batch.c1).norm(dim=-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return probe.eval()


def probe_rows(cfg: ProbeConfig, train: Tokens, heldout: Tokens) -> list[dict]:
    rows = []
    for n in cfg.frames:
        part = train.head(n)
        center = part.c1.mean(0)
        row = {"training frames": len(part.c1), "held-out frames": len(heldout.c1)}
        row["mean c1 (cm)"] = median_cm(center.expand_as(heldout.c1), heldout.c1)
        dim = part.tokens.shape[-1]
        for name in PROBES:
            torch.manual_seed(cfg.seed)  # the same initial weights in every row
            net = fit(make_probe(name, dim, center), part, cfg.steps, cfg.batch_size, cfg.lr, cfg.seed)
            with torch.no_grad():
                row[f"{name}, training (cm)"] = median_cm(net(part), part.c1)
                row[f"{name}, held-out (cm)"] = median_cm(net(heldout), heldout.c1)
        rows.append(row)
    return rows


def probe(cfg: ProbeConfig) -> tuple[list[dict], dict | None]:
    """The probes' table rows and, with ``policy_cot``, the policy's own c1 error on the held-out frames."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_gstvla.analysis.metrics import load_policy

    cfg.validate()
    policy, pre = load_policy(cfg.policy.pretrained_path, cfg.policy)
    sets = {}
    for name, d in (("train", cfg.train), ("heldout", cfg.heldout)):
        ds = LeRobotDataset(d.repo_id, root=d.root, depth_output_unit="m")
        sets[name] = (ds, probed_frames(ds, cfg.reset_only))
    data = {name: frame_tokens(policy, ds, indices) for name, (ds, indices) in sets.items()}
    rows = probe_rows(cfg, data["train"], data["heldout"])
    print(format_table(rows, columns={k: k for k in rows[0]}))
    own = policy_c1_cm(policy, pre, *sets["heldout"]) if cfg.policy_cot else None
    if own is not None:
        error = "no chain gave a c1" if own["c1 (cm)"] is None else f"median c1 error {own['c1 (cm)']:.1f} cm"
        print(
            f"the policy's own DA-CoT on the {len(data['heldout'].c1)} held-out frames: {error} "
            f"({own['parsed']} chains gave a c1)"
        )
    if cfg.out:
        Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.out).write_text(
            json.dumps(
                {
                    "checkpoint": str(cfg.policy.pretrained_path),
                    "reset_only": cfg.reset_only,
                    "rows": rows,
                    "policy_dacot": own,
                },
                indent=2,
            )
        )
    return rows, own


@parser.wrap()
def main_config(cfg: ProbeConfig):
    return probe(cfg)


def main():
    from lerobot.utils.utils import init_logging

    init_logging()
    main_config()


if __name__ == "__main__":
    main()
