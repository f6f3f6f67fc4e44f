"""gstvla-analyze: patch classes from the segmentation, attention shares and opacity statistics against
hand values, and the command on a recorded Fetch episode with a tiny checkpoint."""

import json

import numpy as np
import pytest
import torch

from lerobot_gstvla.analysis.attention import AttentionStats, patch_surfaces


def test_patch_classes_follow_the_segmentation():
    seg = torch.zeros(8, 8, dtype=torch.uint8)
    seg[1, 2] = 2  # one pixel of the task object (id 2) in patch 0 (rows 0-3, cols 0-3)
    seg[6, 6] = 1  # another object in patch 3
    seg[5, 1], seg[5, 2] = 1, 2  # patch 2 shows both: the task object wins
    np.testing.assert_array_equal(patch_surfaces(seg, object_id=2, size=8, patch=4), [0, 2, 0, 1])
    # resized like the depth (nearest-exact): a 4 x 4 map at 8 px, every pixel doubled
    small = torch.tensor([[2, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1]], dtype=torch.uint8)
    np.testing.assert_array_equal(patch_surfaces(small, object_id=2, size=8, patch=4), [0, 2, 2, 1])


def test_attention_shares_and_opacities_by_hand():
    stats = AttentionStats()
    attention = torch.tensor([[0.5, 0.2, 0.2, 0.1], [0.1, 0.3, 0.4, 0.2]])  # 2 queries over 4 patches
    opacity = torch.tensor([0.9, 0.01, 0.5, 0.6])
    valid = torch.tensor([True, True, True, True])
    surface = torch.tensor([0, 2, 2, 1])  # object, rest, rest, another object
    stats.add(attention, opacity, valid, surface)
    # per patch (mean over queries) [0.3, 0.25, 0.3, 0.15]: object 0.3; near-null (patch 1) 0.25; rest 0.45
    assert stats.shares["object"] == [pytest.approx(0.3)]
    assert stats.shares["near-null"] == [pytest.approx(0.25)]
    assert stats.shares["background"] == [pytest.approx(0.45)]
    assert stats.opacities == {
        "object": [pytest.approx(0.9)],
        "other objects": [pytest.approx(0.6)],
        "rest": [pytest.approx(0.01), pytest.approx(0.5)],
    }
    assert stats.object_patch_share == [0.25]
    # an invalid patch carries neither attention nor a Gaussian
    stats2 = AttentionStats()
    stats2.add(attention, opacity, torch.tensor([True, True, True, False]), surface)
    per_patch_valid = 0.3 + 0.25 + 0.3
    assert stats2.shares["object"] == [pytest.approx(0.3 / per_patch_valid)]
    assert stats2.opacities["other objects"] == []
    rows = {r["quantity"]: r for r in stats.table()}
    assert rows["attention share: object"]["paper"] == "60%-70%"
    assert rows["opacity: rest"]["below 0.05"] == pytest.approx(0.5)


def test_analyze_command_on_a_recorded_episode(tmp_path, tiny_config):
    pytest.importorskip("mujoco")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy

    from lerobot_gstvla.envs.configs import GstvlaFetchEnvConfig
    from lerobot_gstvla.scripts.analyze import AnalyzeConfig, analyze
    from lerobot_gstvla.scripts.cli_args import LocalDatasetArg
    from lerobot_gstvla.scripts.record import RecordConfig, RecordDatasetConfig, record

    root = tmp_path / "fetch"
    record(
        RecordConfig(
            env=GstvlaFetchEnvConfig(task="pick_place", observation_height=64, observation_width=64),
            dataset=RecordDatasetConfig(repo_id="local/fetch_pp", root=str(root)),
            episodes=1,
            seed=3,
        )
    )
    ds = LeRobotDataset("local/fetch_pp", root=root)
    torch.manual_seed(0)
    cfg = tiny_config()
    make_policy(cfg, ds_meta=ds.meta).save_pretrained(tmp_path / "ckpt")
    cfg.pretrained_path = tmp_path / "ckpt"
    out = tmp_path / "analysis"
    rows, _ = analyze(
        AnalyzeConfig(
            policy=cfg, dataset=LocalDatasetArg("local/fetch_pp", str(root)), frames=4, out=str(out)
        )
    )
    saved = json.loads((out / "analysis.json").read_text())
    assert saved["frames"] == 4 and saved["skipped_frames"] == 0  # pick_place names the red cube
    shares = {r["quantity"]: r["mean"] for r in rows}
    total = sum(shares[f"attention share: {k}"] for k in ("object", "background", "near-null"))
    assert total == pytest.approx(1.0)
    assert 0 < shares["object patches / valid patches (uniform attention)"] < 0.5  # the cube is in view
    # the rendered depth's errors on the same frames (any dataset with depth; --attention=false skips the rest)
    assert shares["rendered depth: AbsRel"] > 0 and 0 <= shares["rendered depth: delta < 1.25"] <= 1
    depth_only, _ = analyze(
        AnalyzeConfig(
            policy=cfg,
            dataset=LocalDatasetArg("local/fetch_pp", str(root)),
            frames=2,
            out=str(tmp_path / "depth_only"),
            attention=False,
        )
    )
    assert [r["quantity"] for r in depth_only] == ["rendered depth: AbsRel", "rendered depth: delta < 1.25"]
    assert (out / "analysis.png").stat().st_size > 10_000 and (out / "analysis.md").read_text().startswith(
        "quantity"
    )
