"""Checks of the policy's inputs with errors that name the key and the fix: intrinsics K and poses (batched,
shared by the processor steps) and the features a policy server may feed it."""

from __future__ import annotations

import torch
from lerobot.configs.types import FeatureType

from lerobot_gstvla.keys import CameraKeys
from lerobot_gstvla.policy.configuration_gstvla import MAX_PRINCIPAL_POINT_OFFSET


def rigid_transforms(T: torch.Tensor) -> torch.Tensor:
    """(B,) which of the poses T (B, 4, 4) pass check_pose: finite, last row 0 0 0 1, R orthonormal with
    det +1 (to 1e-3), in one batched test."""
    R = T[:, :3, :3].double()
    last = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=R.dtype, device=T.device)
    eye = torch.eye(3, dtype=R.dtype, device=T.device)
    finite = torch.isfinite(T).flatten(1).all(1)
    R = torch.where(finite[:, None, None], R, eye)  # non-finite rows fail on finiteness alone
    orthonormal = (R @ R.transpose(1, 2) - eye).abs().flatten(1).amax(1) <= 1e-3
    bottom = (T[:, 3].double() - last).abs().amax(1) <= 1e-6
    return finite & bottom & orthonormal & (torch.linalg.det(R) >= 0)


def rows_where(mask: torch.Tensor) -> list[int]:
    return [int(i) for i in torch.nonzero(mask).flatten().tolist()]


def check_intrinsics(K: torch.Tensor, key: str, height: int, width: int) -> None:
    """K (B, 3, 3) of images of (height, width) pixels: finite, fx != 0 (negative for a left-right
    mirrored image: LeRobot's LIBERO orientation), fy > 0, last row [0, 0, 1], nothing below the diagonal
    (a transposed K has cx, cy there), principal point inside the image and near its centre."""
    fix = "give the pinhole K of the image as stored: [[fx, s, cx], [0, fy, cy], [0, 0, 1]] in pixels"
    if not torch.isfinite(K).all():
        rows = rows_where(~torch.isfinite(K).flatten(1).all(1))
        raise ValueError(f"{key}: K has non-finite entries in rows {rows}; {fix}")
    if (K[:, 0, 0] == 0).any() or (K[:, 1, 1] <= 0).any():
        raise ValueError(
            f"{key}: focal lengths must be fx != 0 (< 0 for a mirrored image) and fy > 0, got fx={K[:, 0, 0].tolist()}, "
            f"fy={K[:, 1, 1].tolist()}; {fix}"
        )
    lower = torch.stack([K[:, 1, 0], K[:, 2, 0], K[:, 2, 1]], -1)
    if lower.abs().max() > 1e-6 or (K[:, 2, 2] - 1).abs().max() > 1e-6:
        raise ValueError(
            f"{key}: K must be upper triangular with last row [0, 0, 1], got {K[0].tolist()} "
            f"(a transposed K?); {fix}"
        )
    cx, cy = K[:, 0, 2], K[:, 1, 2]
    if (cx < 0).any() or (cx > width).any() or (cy < 0).any() or (cy > height).any():
        raise ValueError(
            f"{key}: principal point (cx, cy) = ({cx.tolist()}, {cy.tolist()}) lies outside the "
            f"{width} x {height} image: K of another resolution? {fix}"
        )
    off = torch.maximum((cx - width / 2).abs() / width, (cy - height / 2).abs() / height)
    if (off > MAX_PRINCIPAL_POINT_OFFSET).any():
        i = int(off.argmax())
        raise ValueError(
            f"{key}: principal point (cx, cy) = ({float(cx[i]):.1f}, {float(cy[i]):.1f}) is far from the "
            f"centre of the {width} x {height} images: K for images of about {2 * float(cx[i]):.0f} x "
            f"{2 * float(cy[i]):.0f} px? {fix} (gstvla-intrinsics rescales a calibration to them)"
        )


def check_served_features(config, features) -> None:
    """What a policy server may feed this policy: every input feature; RGB (HWC uint8) and depth
    ((1, H, W) float, or packed into an HWC uint8 image as ``observation.images.<cam>_depth_packed``,
    the form a robot sends through LeRobot's remote rollout) at any resolution, since the preprocessor
    resizes both and rescales K; K and the state with the checkpoint's shapes."""
    expected = config.input_features
    # a packed depth map stands for the depth map of its camera
    supplied = {
        (CameraKeys(CameraKeys.camera_of(f.name)).depth if CameraKeys.is_packed_depth(f.name) else f.name): f
        for f in features
    }
    if len(supplied) != len(features) or supplied.keys() != expected.keys():
        raise ValueError(
            f"served features {sorted(f.name for f in features)} must be this policy's input features "
            f"{sorted(expected)} (a depth map <cam>_depth either as a (1, H, W) tensor or as "
            f"<cam>_depth_packed, not both)"
        )
    for name, feature in expected.items():
        f = supplied[name]
        if CameraKeys.is_packed_depth(f.name):
            ok, want = (
                f.kind == "rgb" and len(f.shape) == 3 and f.shape[-1] == 3 and f.dtype == "uint8",
                "a packed depth image, HWC uint8 with three channels",
            )
        elif CameraKeys.is_depth(name):
            ok, want = (
                f.kind == "tensor" and len(f.shape) == 3 and f.shape[0] == 1,
                "a (1, H, W) float depth map",
            )
        elif feature.type is FeatureType.VISUAL:
            ok, want = f.kind == "rgb", "an HWC uint8 RGB image"
        else:
            ok, want = (
                f.kind == "tensor" and f.shape == tuple(feature.shape),
                f"a tensor of shape {tuple(feature.shape)}",
            )
        if not ok:
            raise ValueError(f"served feature {f.name} is {f.kind} {f.shape} {f.dtype}; GST-VLA needs {want}")
