"""``lerobot_gstvla.data.alignment`` (is the depth aligned to the colour image?) and the check that
``gstvla-intrinsics`` runs with it on a real LeRobot dataset. The frames are drawn here with numpy: a
table seen at a slant and three boxes of distinct colours at distinct depths, so every edge is known.

Shift convention (checked below): the best shift (dy, dx) carries the depth onto the colour image;
depth whose content sits (3, -5) px from the colour (3 rows down, 5 columns left) gives (-3, 5), and
``np.roll(depth, (-3, 5), axis=(0, 1))`` lines it up again."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from lerobot_layouts import so101_recording

from lerobot_gstvla.data.alignment import colour_edges, depth_edges, edge_agreement
from lerobot_gstvla.data.depth import depth_as_recorded
from lerobot_gstvla.keys import INFO_INTRINSICS
from lerobot_gstvla.scripts.attach_intrinsics import IntrinsicsConfig, _sample_indices, attach_intrinsics
from lerobot_gstvla.scripts.cli_args import LocalDatasetArg

H, W = 96, 128
TABLE = (150, 120, 90)  # grey 125.6 (0.299 R + 0.587 G + 0.114 B)
# top, left, height, width (pixels), depth of the front face (m), colour (grey 87.9, 144.4, 72.1)
BOXES = [
    (20, 14, 30, 30, 0.70, (200, 40, 40)),
    (42, 58, 34, 32, 0.55, (60, 200, 80)),
    (14, 96, 26, 24, 0.80, (40, 60, 220)),
]
OFFSETS = [(0, 0), (4, -3), (-3, 5)]  # where the boxes are in each frame


def scene(offset=(0, 0), rng=None, boxes=BOXES) -> tuple[np.ndarray, np.ndarray]:
    """(rgb uint8 (H, W, 3), depth metres (H, W)): the table 1.0 m away at the top row and 0.6 m at the
    bottom (0.42 % per row: no depth edge), the boxes moved by ``offset``; with ``rng``, grey noise of
    std 3 and depth noise of 0.3 %."""
    rows = np.arange(H, dtype=np.float64)[:, None]
    depth = np.repeat(1.0 - 0.4 * rows / (H - 1), W, axis=1)
    rgb = np.tile(np.asarray(TABLE, np.float64), (H, W, 1))
    for top, left, h, w, z, colour in boxes:
        top, left = top + offset[0], left + offset[1]
        depth[top : top + h, left : left + w] = z
        rgb[top : top + h, left : left + w] = colour
    if rng is not None:
        rgb += rng.normal(0.0, 3.0, rgb.shape)
        depth *= 1.0 + rng.normal(0.0, 0.003, depth.shape)
    return np.clip(np.round(rgb), 0, 255).astype(np.uint8), depth


def _warp(depth: np.ndarray, M) -> np.ndarray:
    """depth'(p) = depth(M p) (nearest), the border replicated (no spurious edge at the image's rim)."""
    flags = cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP
    out = cv2.warpAffine(depth.astype(np.float32), np.asarray(M, np.float64), (W, H), flags=flags,
                         borderMode=cv2.BORDER_REPLICATE)  # fmt: skip
    return out.astype(np.float64)


def moved(depth: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """The depth's content moved by (dy, dx) px: depth'(i, j) = depth(i - dy, j - dx)."""
    return _warp(depth, [[1, 0, -dx], [0, 1, -dy]])


def rescaled(depth: np.ndarray, s: float) -> np.ndarray:
    """depth'(p) = depth(c + s (p - c)) about the centre c: with s = 1.25 the scene looks 1 / 1.25 as
    large, as from a depth imager with a field of view 1.25 x as wide (tan of the half-angle)."""
    cy, cx = H / 2, W / 2
    return _warp(depth, [[s, 0, cx * (1 - s)], [0, s, cy * (1 - s)]])


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(0)
    return [scene(o, rng) for o in OFFSETS]


# --- the edges, by hand --------------------------------------------------------------------------------


def test_depth_edges_by_hand():
    d = np.ones((6, 8))
    d[3:, :4] = 1.02  # a 2 % step between rows 2 and 3: under 3 %, no edge
    d[:, 4:] = 0.5  # a step 1.0 -> 0.5 between columns 3 and 4: 50 % of the nearer 0.5
    d[0, 6] = 0.0  # an invalid pixel: never an edge, never a neighbour (0.5 next to 0 is no jump)
    expected = np.zeros((6, 8), bool)
    expected[:, 3:5] = True  # both sides of the step, 6 rows x 2 = 12 pixels in one run (>= 10)
    np.testing.assert_array_equal(depth_edges(d), expected)
    d[4, 1] = 0.8  # a lone spike (20 %): the 3 x 3 median removes it ...
    np.testing.assert_array_equal(depth_edges(d), expected)
    # the median alone removes a spike (min_run=1 keeps every run) ...
    spike = np.ones((7, 7))
    spike[3, 3] = 0.8
    assert depth_edges(spike, min_run=1).sum() == 0
    # ... but not next to a hole (its window is not all valid): the spike and its 3 valid 4-neighbours
    # are 4 edge pixels, a run under 10, dropped by default
    spike[2, 3] = 0.0
    assert depth_edges(spike, min_run=1).sum() == 4
    assert depth_edges(spike).sum() == 0
    assert not depth_edges(np.full((6, 8), 0.7)).any()


def test_colour_edges_by_hand():
    grey = np.full((8, 10), 50, np.uint8)
    grey[:, 5:] = 150  # a step of 100 between columns 4 and 5: Sobel 4 x 100 = 400 at columns 4 and 5
    # threshold max(40, 0.25 x 400) = 100: columns 4, 5; dilated by 1 px: columns 3-6
    expected = np.zeros((8, 10), bool)
    expected[:, 3:7] = True
    np.testing.assert_array_equal(colour_edges(np.repeat(grey[..., None], 3, axis=2)), expected)
    # float RGB in [0, 1] (as LeRobot returns it) is the same image
    rgb = np.repeat(grey[..., None], 3, axis=2).astype(np.float32) / 255.0
    np.testing.assert_array_equal(colour_edges(rgb), expected)
    # noise of std 3 in each channel: the largest channel's Sobel magnitude stays under the floor of 48
    noise = np.clip(128 + np.random.default_rng(1).normal(0, 3, (64, 64, 3)), 0, 255).astype(np.uint8)
    assert colour_edges(noise).mean() < 0.01
    # a red box on a grey table of the same luminance (0.299 R + 0.587 G + 0.114 B = 90): no grey edge,
    # an edge of 4 x 110 in R all the same
    table = np.full((8, 10, 3), 90, np.uint8)
    table[:, 5:] = (200, 33, 73)
    np.testing.assert_array_equal(colour_edges(table), expected)


# --- the verdicts on synthetic frames ------------------------------------------------------------------


def test_aligned_frames(frames):
    r = edge_agreement(frames)
    print("aligned:", r.summary())
    assert r.verdict == "aligned" and r.best_shift == (0, 0)
    assert r.score_at_zero >= 0.95 and r.median_score < 0.3
    assert r.scores.shape == (17, 17) and r.n_depth_edges > 1000


def test_shifted_depth_is_misaligned_and_the_best_shift_undoes_it(frames):
    r = edge_agreement([(rgb, moved(d, 3, -5)) for rgb, d in frames])
    print("shifted (3, -5):", r.summary())
    assert r.verdict == "misaligned"
    assert r.best_shift == (-3, 5)  # carries the depth back onto the colour
    assert r.best_score >= 0.95 and r.score_at_zero < 0.2
    # the convention: moving the depth by the best shift lines it up again
    back = edge_agreement([(rgb, moved(moved(d, 3, -5), *r.best_shift)) for rgb, d in frames])
    assert back.verdict == "aligned" and back.best_shift == (0, 0)


def test_rescaled_depth_is_not_aligned(frames):
    # a depth imager with a 1.25 x wider field: each box outline moves by 0.2 x its distance from the
    # centre, each in another direction; no single shift lines them up
    r = edge_agreement([(rgb, rescaled(d, 1.25)) for rgb, d in frames])
    print("rescaled 1.25:", r.summary())
    assert r.verdict != "aligned"
    assert r.score_at_zero < 0.5


def test_flat_plane_and_no_colour_contrast_are_undetermined():
    rng = np.random.default_rng(2)
    flat = [scene(o, rng, boxes=[]) for o in OFFSETS]  # the slanted table alone
    r = edge_agreement(flat)
    print("flat:", r.summary())
    assert r.verdict == "undetermined" and r.n_depth_edges == 0
    # the boxes painted the table's colour: depth edges, but no colour edges at them
    same = [scene(o, rng, boxes=[b[:5] + (TABLE,) for b in BOXES]) for o in OFFSETS]
    r = edge_agreement(same)
    print("no colour contrast:", r.summary())
    assert r.verdict == "undetermined" and r.n_depth_edges > 1000 and r.best_score < 0.1


def test_sample_indices_spread_over_episodes():
    # 2 episodes of 3 frames, 8 wanted: 4 an episode, capped at the 3 frames each has
    assert _sample_indices([(0, 3), (3, 6)], 8) == [0, 1, 2, 3, 4, 5]
    # 20 episodes of 10 frames, 8 wanted: episodes 0, 3, 5, 8, 11, 14, 16, 19, the middle frame of each
    ranges = [(10 * e, 10 * e + 10) for e in range(20)]
    assert _sample_indices(ranges, 8) == [5, 35, 55, 85, 115, 145, 165, 195]


# --- gstvla-intrinsics on a real LeRobot dataset -------------------------------------------------------

REPO_ID = "local/so101_rgbd"


def _make_dataset(root: Path, depth_shift: tuple[int, int], depth_boxes: bool = True) -> Path:
    """An SO-101 recording with a RealSense "front" (tests/lerobot_layouts.py, LeRobot's own functions):
    2 episodes of 3 frames of the scene, depth uint16 millimetres moved by ``depth_shift`` (without the
    boxes: the table alone)."""
    rng = np.random.default_rng(3)

    def frame(episode: int, offset: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        rgb, depth = scene((offset[0] + episode, offset[1] - episode), rng)
        if not depth_boxes:
            depth = scene(rng=rng, boxes=[])[1]
        return rgb, depth_as_recorded(moved(depth, *depth_shift))

    so101_recording(root, [[frame(e, o) for o in OFFSETS] for e in range(2)], video=False, repo_id=REPO_ID)
    return root


@pytest.fixture(scope="module")
def datasets(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("rgbd")
    return {
        "aligned": _make_dataset(base / "aligned", (0, 0)),
        "shifted": _make_dataset(base / "shifted", (3, -5)),
        "flat": _make_dataset(base / "flat", (0, 0), depth_boxes=False),
    }


def _copy(src: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(src, tmp_path / src.name))


def _cfg(root: Path, **kw) -> IntrinsicsConfig:
    return IntrinsicsConfig(dataset=LocalDatasetArg(repo_id=REPO_ID, root=str(root)), fov=69.4, **kw)


def test_command_on_aligned_depth_writes_k(datasets, tmp_path, capsys):
    root = _copy(datasets["aligned"], tmp_path)
    K, _ = attach_intrinsics(_cfg(root))
    out = capsys.readouterr().out
    print(out)
    assert "front_depth alignment to front: aligned: score 1.00 at (0, 0)" in out
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["features"]["observation.images.front"]["info"][INFO_INTRINSICS] == K


def test_command_on_shifted_depth_refuses_and_writes_nothing(datasets, tmp_path, capsys):
    root = _copy(datasets["shifted"], tmp_path)
    before = (root / "meta" / "info.json").read_text()
    with pytest.raises(ValueError) as e:
        attach_intrinsics(_cfg(root))
    msg = str(e.value)
    print(msg)
    assert "camera 'front'" in msg and "(dy, dx) = (-3, 5) px" in msg
    assert "rs.align(rs.stream.color)" in msg and "re-record" in msg and "Nothing was written" in msg
    assert "misaligned: score" in capsys.readouterr().out
    assert (root / "meta" / "info.json").read_text() == before
    # --check_alignment=false skips the check and writes K
    K, _ = attach_intrinsics(_cfg(root, check_alignment=False))
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["features"]["observation.images.front"]["info"][INFO_INTRINSICS] == K


def test_command_warns_when_undetermined(datasets, tmp_path, caplog, capsys):
    # the boxes in the RGB but the depth of the table alone: no depth edges -> a warning, K written
    root = _copy(datasets["flat"], tmp_path)
    with caplog.at_level(logging.WARNING):
        K, _ = attach_intrinsics(_cfg(root))
    assert "alignment to front: undetermined" in capsys.readouterr().out
    assert "could not tell whether the depth is aligned" in caplog.text
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["features"]["observation.images.front"]["info"][INFO_INTRINSICS] == K
