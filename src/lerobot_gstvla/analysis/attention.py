"""The paper's analysis of where the pooling attention goes (docs/method.md §8), on frames
with instance segmentation.

For each frame the checkpoint's GST runs on the RGB, depth and K (as in inference), and every patch's
Gaussian gets a class from the segmentation resized to the model's resolution like the depth
(``nearest-exact``):

- ``near-null``: opacity below ``NULL_OPACITY`` (0.05, the paper's figure for Gaussians on specular
  and textureless surfaces), whatever it lies on;
- ``object``: the patch shows the object the instruction names (any of its pixels: a 5 cm cube covers
  20-50 pixels at 128 px, less than one 16 x 16 patch, so a majority rule would find no object patch);
- ``background``: every other patch with valid depth (table, floor, robot, the other objects).

The pooling attention's share of each class is the attention mass on its patches, averaged over the
N_g queries and the frames (the paper reports 60-70 % object, 20-30 % background, 5-15 % near-null).
Opacity statistics are given per surface class (object, other objects, rest), before the near-null
split. Patches without valid depth carry no Gaussian and no attention.

The depth the Gaussian field renders (L_depth's rendering, every pixel of its target resolution) is
compared with the target depth by the two standard monocular-depth errors, per image over its valid
pixels and then averaged over images: AbsRel = mean |D_render - D| / D and delta < 1.25 = the share of
pixels with max(D_render / D, D / D_render) < 1.25. Both are metric: L_depth's SILog term is partly scale
invariant (lambda), and these numbers show whatever scale the field settled on.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

NULL_OPACITY = 0.05
DELTA = 1.25
PAPER_SHARES = {"object": (0.60, 0.70), "background": (0.20, 0.30), "near-null": (0.05, 0.15)}
SURFACES = ("object", "other objects", "rest")


@dataclass
class AttentionStats:
    """Per-frame shares of the pooling attention and the opacities of each surface class."""

    shares: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in PAPER_SHARES})
    opacities: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in SURFACES})
    object_patches: list[int] = field(default_factory=list)
    object_patch_share: list[float] = field(default_factory=list)  # what uniform attention would give

    def add(self, attention: torch.Tensor, opacity: torch.Tensor, valid: torch.Tensor, surface: torch.Tensor):
        """One frame: attention (N_g, N_p), opacity (N_p,), valid (N_p,) bool, surface (N_p,) long with
        0 = object, 1 = other objects, 2 = rest (indices of ``SURFACES``)."""
        per_patch = attention.float().mean(0)  # (N_p,): the queries' average attention on each patch
        null = valid & (opacity < NULL_OPACITY)
        obj = valid & ~null & (surface == 0)
        background = valid & ~null & (surface != 0)
        total = float(per_patch[valid].sum())
        for name, mask in (("object", obj), ("background", background), ("near-null", null)):
            self.shares[name].append(float(per_patch[mask].sum()) / total)
        for i, name in enumerate(SURFACES):
            self.opacities[name] += opacity[valid & (surface == i)].tolist()
        self.object_patches.append(int((valid & (surface == 0)).sum()))
        self.object_patch_share.append(self.object_patches[-1] / max(int(valid.sum()), 1))

    def table(self) -> list[dict]:
        rows = []
        for name, (lo, hi) in PAPER_SHARES.items():
            values = np.asarray(self.shares[name])
            rows.append(
                {
                    "quantity": f"attention share: {name}",
                    "mean": float(values.mean()),
                    "std": float(values.std()),
                    "paper": f"{lo:.0%}-{hi:.0%}",
                    "n": len(values),
                }
            )
        share = np.asarray(self.object_patch_share)
        rows.append(
            {
                "quantity": "object patches / valid patches (uniform attention)",
                "mean": float(share.mean()),
                "std": float(share.std()),
                "n": len(share),
            }
        )
        for name in SURFACES:
            values = np.asarray(self.opacities[name])
            if len(values):
                rows.append(
                    {
                        "quantity": f"opacity: {name}",
                        "mean": float(values.mean()),
                        "median": float(np.median(values)),
                        f"below {NULL_OPACITY}": float((values < NULL_OPACITY).mean()),
                        "n": len(values),
                    }
                )
        return rows


def depth_errors(rendered: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> tuple[float, float]:
    """AbsRel and the delta < 1.25 share of one image's valid pixels (flat tensors of equal length)."""
    r, t = rendered[valid].double(), target[valid].double()
    if not len(t):
        raise ValueError("the image has no valid target depth")
    abs_rel = float(((r - t).abs() / t).mean())
    ratio = torch.maximum(r / t.clamp_min(1e-9), t / r.clamp_min(1e-9))
    return abs_rel, float((ratio < DELTA).double().mean())


@dataclass
class DepthStats:
    """Per-image depth errors of the rendered Gaussian field."""

    abs_rel: list[float] = field(default_factory=list)
    delta1: list[float] = field(default_factory=list)

    def add(self, rendered: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> None:
        a, d = depth_errors(rendered, target, valid)
        self.abs_rel.append(a)
        self.delta1.append(d)

    def table(self) -> list[dict]:
        return [
            {
                "quantity": name,
                "mean": float(np.mean(v)),
                "std": float(np.std(v)),
                "median": float(np.median(v)),
                "n": len(v),
            }
            for name, v in (
                ("rendered depth: AbsRel", self.abs_rel),
                (f"rendered depth: delta < {DELTA}", self.delta1),
            )
        ]


def patch_surfaces(segmentation: torch.Tensor, object_id: int, size: int, patch: int) -> torch.Tensor:
    """Segmentation (H, W) ids -> surface class per patch (N_p,), row-major over the (size / patch)^2
    grid: 0 where the patch shows ``object_id``, else 1 where it shows another object, else 2."""
    seg = F.interpolate(segmentation[None, None].float(), size=(size, size), mode="nearest-exact")[0, 0]
    cells = (
        seg.reshape(size // patch, patch, size // patch, patch).permute(0, 2, 1, 3).flatten(2)
    )  # (gh, gw, p*p)
    is_object = (cells == object_id).any(-1)
    other = ((cells > 0) & (cells != object_id)).any(-1)
    surface = torch.full(is_object.shape, 2, dtype=torch.long)
    surface[other] = 1
    surface[is_object] = 0
    return surface.flatten()


def shares_figure(stats: AttentionStats, path) -> None:
    """Bars of the measured attention shares beside the paper's ranges, and opacity histograms."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    names = list(PAPER_SHARES)
    means = [np.mean(stats.shares[n]) for n in names]
    stds = [np.std(stats.shares[n]) for n in names]
    x = np.arange(len(names))
    left.bar(x, means, yerr=stds, color=["tab:red", "tab:gray", "tab:blue"], label="this checkpoint")
    for i, n in enumerate(names):
        lo, hi = PAPER_SHARES[n]
        left.fill_between(
            [i - 0.4, i + 0.4], lo, hi, color="k", alpha=0.15, label="paper" if i == 0 else None
        )
    left.set_xticks(x, names)
    left.set_ylabel("share of pooling attention")
    left.set_ylim(0, 1)
    left.legend()
    bins = np.linspace(0, 1, 21)
    for name in SURFACES:
        if stats.opacities[name]:
            right.hist(stats.opacities[name], bins=bins, alpha=0.5, density=True, label=name)
    right.axvline(NULL_OPACITY, color="k", linestyle="--", label=f"near-null ({NULL_OPACITY})")
    right.set_xlabel("Gaussian opacity")
    right.set_ylabel("density")
    right.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
