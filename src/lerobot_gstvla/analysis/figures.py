"""Pictures of what GST-VLA perceives and reasons: the Gaussian field (docs/method.md §2) projected into
the image and shown in 3D, the pooling queries' attention over the patch grid, and the generated DA-CoT
(docs/method.md §5) drawn into the image.

:func:`capture` runs a policy once on a preprocessed batch and returns a :class:`FieldView` of NumPy
arrays; everything else draws a FieldView (matplotlib; :func:`log_rerun` when rerun is installed).

Conventions as in ``model/geometry.py``: OpenCV camera frame (x right, y down, z forward, metres) and
continuous pixel coordinates (pixel (row i, col j) has its centre at (j + 0.5, i + 0.5)), so images are
shown with ``extent=(0, W, H, 0)`` and a projected point lands where the model's geometry puts it.
"""

from __future__ import annotations

import textwrap
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; no display is needed or opened

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402

from lerobot_gstvla.dacot.schema import WAYPOINTS, DaCoT, parse, render  # noqa: E402
from lerobot_gstvla.data.poses import project  # noqa: E402

MIN_DEPTH_M = 1e-3  # Gaussians closer than this (or behind the camera) are not projected
OPACITY_CMAP = "viridis"
ATTENTION_CMAP = "magma"
WAYPOINT_STYLE = {"pre_grasp": ("^", "tab:orange"), "grasp": ("v", "tab:red"), "retract": ("s", "tab:purple")}


@dataclass
class FieldView:
    """One observation's Gaussian field, pooling attention and DA-CoT, as NumPy arrays."""

    image: np.ndarray  # (H, W, 3) float in [0, 1]: the picture drawn on
    K: np.ndarray  # (3, 3) intrinsics of that picture
    means: np.ndarray  # (N_p, 3) Gaussian centres c_k, camera frame, metres
    log_scales: np.ndarray  # (N_p, 3) log std per camera axis
    opacities: np.ndarray  # (N_p,) alpha_k
    valid: np.ndarray  # (N_p,) bool, patches with valid depth
    grid: tuple[int, int]  # (gh, gw) patch grid, row-major as the N_p axis
    attention: np.ndarray | None  # (N_g, N_p) pooling weights; None for average pooling
    task: str = ""
    cot_text: str = ""  # generated DA-CoT
    cot: DaCoT | None = None  # its parsed record
    target: DaCoT | None = None  # the frame's annotated DA-CoT, when the data has one
    ee_position: np.ndarray | None = None  # (3,) current end-effector, camera frame (waypoint origin)


# ---- geometry (pure functions) ---------------------------------------------------------------------


def project_points(points: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection: (N, 3) camera-frame points -> (N, 2) pixel (u, v) and (N,) depth z."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    with np.errstate(divide="ignore", invalid="ignore"):  # z = 0 gives inf; callers keep z > MIN_DEPTH_M
        return project(points, K), points[:, 2]


def projection_jacobian(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """d(u, v)/d(x, y, z) of the pinhole projection at each point: (N, 2, 3)."""
    x, y, z = np.asarray(points, np.float64).reshape(-1, 3).T
    fx, s, fy = K[0, 0], K[0, 1], K[1, 1]
    J = np.zeros((x.size, 2, 3))
    J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = fx / z, s / z, -(fx * x + s * y) / z**2
    J[:, 1, 1], J[:, 1, 2] = fy / z, -fy * y / z**2
    return J


def image_covariances(means: np.ndarray, log_scales: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Image-plane covariance J Sigma J^T (pixels^2) of axis-aligned Gaussians: (N, 2, 2)."""
    J = projection_jacobian(means, K)
    var = np.exp(2.0 * np.asarray(log_scales, np.float64).reshape(-1, 3))  # (N, 3) diagonal of Sigma
    return np.einsum("nij,nj,nkj->nik", J, var, J)


def ellipse_axes(cov2d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 2, 2) covariances -> 1-sigma semi-axes (major, minor) in pixels and the major axis' angle
    in degrees from +u towards +v."""
    evals, evecs = np.linalg.eigh(cov2d)  # ascending eigenvalues
    major, minor = np.sqrt(np.clip(evals[:, 1], 0, None)), np.sqrt(np.clip(evals[:, 0], 0, None))
    angle = np.degrees(np.arctan2(evecs[:, 1, 1], evecs[:, 0, 1]))
    return major, minor, angle


def attention_grid(attention: np.ndarray, grid: tuple[int, int], reduce: str = "mean") -> np.ndarray:
    """(N_g, N_p) pooling weights -> (gh, gw) map: their mean or max over the N_g queries."""
    if reduce not in ("mean", "max"):
        raise ValueError(f"reduce={reduce!r}; expected 'mean' or 'max'")
    values = attention.mean(axis=0) if reduce == "mean" else attention.max(axis=0)
    return values.reshape(grid)


def waypoint_positions(record: DaCoT, ee_position: np.ndarray) -> dict[str, np.ndarray]:
    """Camera-frame positions of the c4 waypoints: the current end effector plus each delta's translation."""
    return {
        w: np.asarray(ee_position, np.float64) + np.asarray(getattr(record, w)[:3])
        for w in WAYPOINTS
        if getattr(record, w) is not None
    }


# ---- running the policy ----------------------------------------------------------------------------


def single_frame_batch(frame: dict) -> dict:
    """A dataset frame or env observation as a batch of one: every tensor / array gets a leading batch
    dimension and ``task`` becomes a list (what the preprocessor expects)."""
    import torch

    batch = {}
    for key, value in frame.items():
        if isinstance(value, np.ndarray):
            value = torch.from_numpy(value)
        if isinstance(value, torch.Tensor):
            batch[key] = value[None]
        elif key == "task":
            batch[key] = [value] if isinstance(value, str) else list(value)
    return batch


def capture(
    policy,
    batch: dict,
    image: np.ndarray,
    ee_position: np.ndarray | None = None,
    target: DaCoT | None = None,
    noise=None,
) -> FieldView:
    """Run ``policy`` (a GSTVLAPolicy) on one preprocessed ``batch`` (batch size 1) and collect its field,
    pooling attention and generated DA-CoT. ``image`` (H, W, 3) in [0, 1] is the picture to draw on (any
    resolution of the same camera: K is rescaled to it). With several cameras, what is drawn is the
    reference (first) camera's: its Gaussians and the pooling attention on its patches."""

    from lerobot_gstvla.keys import CameraKeys
    from lerobot_gstvla.model.geometry import resize_intrinsics

    keys = CameraKeys(policy.config.camera_name)
    images, K = batch[keys.image], batch[keys.intrinsics]
    if images.shape[0] != 1:
        raise ValueError(f"capture draws one observation; the batch holds {images.shape[0]}")
    perception = policy.perceive(batch)
    g = perception.gst
    if g.field is None:
        raise ValueError(
            f"gst.token_type={policy.config.gst.token_type!r} has no Gaussians to draw; "
            "visualise a policy with gst.token_type='gaussian'"
        )
    policy.predict_action_chunk(batch, noise=noise)  # fills last_cot
    text = policy.last_cot[0] if policy.last_cot else ""
    image = np.asarray(image, np.float32)
    K_image = resize_intrinsics(K[0].detach().cpu().double(), tuple(images.shape[-2:]), image.shape[:2])
    f = g.field
    n = f.valid.shape[1]  # the reference camera's tokens come first
    return FieldView(
        image=image,
        K=K_image.numpy(),
        means=f.means[0].cpu().numpy(),
        log_scales=f.log_scales[0].cpu().numpy(),
        opacities=f.opacities[0].cpu().numpy(),
        valid=f.valid[0].cpu().numpy(),
        grid=tuple(policy.model.gst.grid),
        attention=None if g.pool_attention is None else g.pool_attention[0, :, :n].cpu().numpy(),
        task=batch["task"][0] if "task" in batch else "",
        cot_text=text,
        cot=parse(text).record,
        target=target,
        ee_position=None if ee_position is None else np.asarray(ee_position, np.float64),
    )


# ---- panels ------------------------------------------------------------------------------------------


def show_image(ax, view: FieldView, title: str) -> None:
    H, W = view.image.shape[:2]
    ax.imshow(view.image, extent=(0, W, H, 0), interpolation="nearest")
    ax.set_xlim(0, W)
    ax.set_ylim(H, 0)
    ax.set_title(title, fontsize=10)
    ax.set_xticks([])
    ax.set_yticks([])


def draw_gaussians_2d(ax, view: FieldView, n_sigma: float = 1.0):
    """Projected Gaussians as n-sigma ellipses coloured by opacity; returns the colour mappable."""
    show_image(ax, view, f"Gaussian field projected ({n_sigma:g}-sigma ellipses)")
    uv, z = project_points(view.means, view.K)
    keep = view.valid & (z > MIN_DEPTH_M)
    major, minor, angle = ellipse_axes(image_covariances(view.means[keep], view.log_scales[keep], view.K))
    norm = plt.Normalize(0.0, 1.0)
    cmap = plt.get_cmap(OPACITY_CMAP)
    for (u, v), a, b, ang, alpha in zip(uv[keep], major, minor, angle, view.opacities[keep], strict=True):
        ax.add_patch(
            Ellipse(
                (u, v),
                2 * n_sigma * a,
                2 * n_sigma * b,
                angle=ang,
                fill=False,
                lw=1.2,
                edgecolor=cmap(norm(alpha)),
            )
        )
    ax.scatter(uv[keep, 0], uv[keep, 1], c=view.opacities[keep], cmap=cmap, norm=norm, s=6)
    return plt.cm.ScalarMappable(norm=norm, cmap=cmap)


def draw_attention(ax, view: FieldView, weights: np.ndarray, title: str, vmin: float, vmax: float):
    """A (gh, gw) map of pooling weights over the image; returns the image artist (for a colourbar)."""
    show_image(ax, view, title)
    H, W = view.image.shape[:2]
    return ax.imshow(
        weights,
        extent=(0, W, H, 0),
        cmap=ATTENTION_CMAP,
        alpha=0.6,
        vmin=vmin,
        vmax=max(vmax, vmin + 1e-9),
        interpolation="nearest",
    )


def top_queries(attention: np.ndarray, n: int) -> np.ndarray:
    """Indices of the ``n`` most focused queries (largest single weight), most focused first."""
    return np.argsort(-attention.max(axis=1), kind="stable")[:n]


def draw_field_3d(ax, view: FieldView, max_gaussians: int = 200, resolution: int = 10) -> None:
    """Oriented (camera-axis-aligned) 1-sigma ellipsoids, alpha by opacity; the most opaque
    ``max_gaussians`` when there are more. Plotted with x right, z forward, -y up. The view box spans
    the 2nd-98th percentile of the centres (padded) and clips what lies outside; an ellipsoid wider than
    half the box would hide the scene and is drawn as its centre only. The title counts both."""
    idx = np.flatnonzero(view.valid)
    idx = idx[np.argsort(-view.opacities[idx], kind="stable")[:max_gaussians]]
    m, std = view.means[idx], np.exp(view.log_scales[idx])  # (n, 3), (n, 3)
    lo, hi = (
        (np.percentile(m, 2, axis=0), np.percentile(m, 98, axis=0)) if len(idx) else (np.zeros(3), np.ones(3))
    )
    pad = 0.25 * float((hi - lo).max()) + 1e-2
    lo, hi = np.minimum(lo - pad, [np.inf, np.inf, 0.0]), hi + pad  # z from the camera on
    fits = std.max(axis=1) <= float((hi - lo).max()) / 2
    outside = int((~((m >= lo) & (m <= hi)).all(axis=1)).sum())
    cmap = plt.get_cmap(OPACITY_CMAP)
    th, ph = np.meshgrid(np.linspace(0, 2 * np.pi, resolution), np.linspace(0, np.pi, resolution // 2 + 1))
    sphere = np.stack([np.cos(th) * np.sin(ph), np.sin(th) * np.sin(ph), np.cos(ph)])  # (3, r, r)
    for k, s in zip(idx[fits], std[fits], strict=True):
        x, y, z = view.means[k][:, None, None] + s[:, None, None] * sphere
        alpha = float(view.opacities[k])
        ax.plot_surface(
            x, z, -y, color=cmap(alpha), alpha=0.15 + 0.6 * alpha, linewidth=0, shade=False, axlim_clip=True
        )
    ax.scatter(
        m[:, 0],
        m[:, 2],
        -m[:, 1],
        c=view.opacities[idx],
        cmap=cmap,
        vmin=0,
        vmax=1,
        s=5,
        label="Gaussian centres",
        axlim_clip=True,
    )
    ax.scatter([0], [0], [0], marker="^", color="k", s=30, label="camera")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[2], hi[2])
    ax.set_zlim(-hi[1], -lo[1])
    ax.set_xlabel("x right (m)", fontsize=8)
    ax.set_ylabel("z forward (m)", fontsize=8)
    ax.set_zlabel("-y up (m)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.view_init(elev=20, azim=-110)
    shown = f"{len(idx)} of {int(view.valid.sum())}" if len(idx) < view.valid.sum() else f"all {len(idx)}"
    title = f"3D field, camera frame: {shown} valid Gaussians, 1-sigma"
    notes = [f"{int((~fits).sum())} too wide: centre only"] if not fits.all() else []
    notes += [f"{outside} centres outside the view"] if outside else []
    ax.set_title(title + ("\n(" + "; ".join(notes) + ")" if notes else ""), fontsize=10)
    ax.legend(loc="upper left", fontsize=7)


DACOT_MARKERS = {  # kind -> (marker, colour, size, legend label)
    "ee": ("o", "tab:cyan", 90, "end effector (state)"),
    "c1": ("*", "yellow", 220, "c1 centroid"),
    "c2": ("P", "lime", 90, "c2 contact point"),
    **{w: (m, c, 90, f"c4 {w.replace('_', '-')}") for w, (m, c) in WAYPOINT_STYLE.items()},
}


def draw_dacot(ax, view: FieldView) -> None:
    """c1, the c2 contact point and the c4 waypoint path (from the current end effector) in the image:
    filled markers and a solid path for the generated DA-CoT, hollow ones and a dashed path for the
    annotation."""
    from matplotlib.lines import Line2D

    show_image(ax, view, "DA-CoT in the image (filled: generated, hollow: annotation)")
    drawn: set[str] = set()

    def mark(p, kind: str, filled: bool) -> None:
        uv, z = project_points(p, view.K)
        if z[0] <= MIN_DEPTH_M:  # behind the camera: nothing to project
            return
        marker, color, size, _ = DACOT_MARKERS[kind]
        ax.scatter(
            uv[:, 0],
            uv[:, 1],
            marker=marker,
            s=size,
            linewidths=1.8,
            zorder=3,
            facecolors=color if filled else "none",
            edgecolors="black" if filled else color,
        )
        drawn.add(kind)

    if view.ee_position is not None:
        mark(view.ee_position, "ee", True)
    no_origin = False
    for record, filled in ((view.cot, True), (view.target, False)):
        if record is None:
            continue
        if record.centroid is not None:
            mark(np.asarray(record.centroid), "c1", filled)
            if record.contact_offset is not None:
                mark(np.add(record.centroid, record.contact_offset), "c2", filled)
        if view.ee_position is None:
            no_origin |= any(getattr(record, w) is not None for w in WAYPOINTS)
            continue
        points = waypoint_positions(record, view.ee_position)
        if points:
            uv, z = project_points(np.stack([view.ee_position, *points.values()]), view.K)
            ok = z > MIN_DEPTH_M
            ax.plot(uv[ok, 0], uv[ok, 1], "-" if filled else "--", color="white", lw=1.3, zorder=2)
        for w, p in points.items():
            mark(p, w, filled)
    handles = [
        Line2D([], [], ls="", marker=m, ms=np.sqrt(size) * 0.8, mfc=c, mec="black", label=label)
        for kind, (m, c, size, label) in DACOT_MARKERS.items()
        if kind in drawn
    ]
    if handles:
        ax.legend(
            handles=handles,
            loc="upper center",
            bbox_to_anchor=(0.5, -0.01),
            ncol=3,
            fontsize=7,
            frameon=False,
            columnspacing=1.0,
            handletextpad=0.2,
        )
    notes = [] if handles else ["no c1 / c2 / c4 to draw"]
    if no_origin:
        notes.append("waypoints not drawn: no end-effector position")
    if notes:
        ax.text(
            0.5,
            0.04,
            "\n".join(notes),
            transform=ax.transAxes,
            ha="center",
            va="bottom",
            color="white",
            fontsize=8,
            bbox={"facecolor": "black", "alpha": 0.6},
        )


def draw_text(ax, view: FieldView, width: int = 58, max_lines: int = 9) -> None:
    """The task, the generated DA-CoT text (wrapped, cut at ``max_lines``) and the annotation."""
    ax.axis("off")

    def block(text: str) -> str:
        text = "".join(c if c.isprintable() else f"\\x{ord(c):02x}" for c in text)  # generated control bytes
        lines = textwrap.wrap(text, width) or ["(empty)"]
        return "\n".join(lines[:max_lines] + (["..."] if len(lines) > max_lines else []))

    parsed = [
        f
        for f in (
            "centroid",
            "contact_offset",
            "approach_normal",
            "object_to_target",
            "object_to_table",
            *WAYPOINTS,
        )
        if view.cot is not None and getattr(view.cot, f) is not None
    ]
    parts = [
        ("task", view.task or "(none)"),
        ("generated DA-CoT", view.cot_text),
        ("parsed fields", ", ".join(parsed) or "none"),
    ]
    if view.target is not None:
        parts.append(("annotation", render(view.target)))
    text = "\n\n".join(f"{k}:\n{block(v)}" for k, v in parts)
    ax.text(0.0, 1.0, text, va="top", ha="left", family="monospace", fontsize=7.5, transform=ax.transAxes)
    ax.set_title("Task and reasoning", fontsize=10, loc="left")


# ---- the figure ----------------------------------------------------------------------------------


def field_figure(
    view: FieldView,
    n_queries: int = 4,
    max_gaussians_3d: int = 200,
    dpi: int = 100,
    size: tuple[float, float] = (16.0, 10.0),
):
    """The whole picture: projected Gaussians, mean pooling attention, 3D field (top); DA-CoT overlay,
    the ``n_queries`` most focused queries, the text (bottom). ``size`` inches at ``dpi``."""
    fig = plt.figure(figsize=size, dpi=dpi)
    grid = fig.add_gridspec(2, 3, left=0.02, right=0.98, top=0.92, bottom=0.08, wspace=0.22, hspace=0.22)
    ax = fig.add_subplot(grid[0, 0])
    fig.colorbar(draw_gaussians_2d(ax, view), ax=ax, fraction=0.046, pad=0.02, label="opacity alpha")
    ax = fig.add_subplot(grid[0, 1])
    if view.attention is None:
        show_image(ax, view, "average pooling: no attention weights")
    else:
        mean = attention_grid(view.attention, view.grid, "mean")
        n_g = view.attention.shape[0]
        im = draw_attention(
            ax,
            view,
            mean,
            f"pooling attention, mean of the {n_g} queries per patch",
            float(mean.min()),
            float(mean.max()),
        )
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02, label="weight (sums to 1 over patches)")
    draw_field_3d(fig.add_subplot(grid[0, 2], projection="3d"), view, max_gaussians_3d)
    draw_dacot(fig.add_subplot(grid[1, 0]), view)
    if view.attention is not None and n_queries > 0:
        cols = int(np.ceil(np.sqrt(n_queries)))
        sub = grid[1, 1].subgridspec(int(np.ceil(n_queries / cols)), cols, wspace=0.05, hspace=0.25)
        vmax = float(view.attention.max()) or 1.0
        for i, q in enumerate(top_queries(view.attention, n_queries)):
            ax = fig.add_subplot(sub[i // cols, i % cols])
            weights = view.attention[q].reshape(view.grid)
            im = draw_attention(ax, view, weights, f"query {q} (max {weights.max():.3f})", 0.0, vmax)
        fig.colorbar(im, ax=fig.axes[-n_queries:], fraction=0.046, pad=0.02, label="weight")
    draw_text(fig.add_subplot(grid[1, 2]), view)
    fig.suptitle("GST-VLA: Gaussian spatial tokens, pooling attention and DA-CoT", fontsize=13)
    return fig


def save_field_figure(view: FieldView, path: str | Path, **kw) -> Path:
    """Draw :func:`field_figure` and write it as a PNG of exactly size * dpi pixels."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig = field_figure(view, **kw)
    fig.savefig(path, format="png")
    plt.close(fig)
    return path


# ---- rerun ---------------------------------------------------------------------------------------


def log_rerun(view: FieldView, path: str | Path) -> Path:
    """Write the field, image, attention and DA-CoT to a rerun recording file (open with ``rerun FILE``)."""
    try:
        import rerun as rr
    except ImportError as e:
        raise ImportError(
            "rerun logging needs the rerun SDK: pip install rerun-sdk (or leave --rerun off)"
        ) from e
    path = Path(path)
    rr.init("gstvla_visualize", spawn=False)
    rr.save(str(path))
    H, W = view.image.shape[:2]
    rr.log("camera", rr.ViewCoordinates.RDF, static=True)  # OpenCV axes
    rr.log("camera/image", rr.Pinhole(image_from_camera=view.K, resolution=[W, H]))
    rr.log("camera/image/rgb", rr.Image((view.image * 255).astype(np.uint8)))
    keep = view.valid
    colors = (plt.get_cmap(OPACITY_CMAP)(view.opacities[keep])[:, :3] * 255).astype(np.uint8)
    rr.log(
        "camera/gaussians",
        rr.Ellipsoids3D(centers=view.means[keep], half_sizes=np.exp(view.log_scales[keep]), colors=colors),
    )
    if view.attention is not None:
        rr.log("camera/image/attention", rr.Tensor(attention_grid(view.attention, view.grid, "mean")))
    rr.log("reasoning", rr.TextDocument(f"task: {view.task}\n\nDA-CoT: {view.cot_text}"))
    return path
