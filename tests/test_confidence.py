"""The run-time DA-CoT confidence and gstvla-confidence's statistics, by hand; the simulator's c1 at reset
against the segmentation. (lerobot-eval writing the cot_log and the command joining it with the outcomes
run in tests/test_lerobot_cli.py.)"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lerobot_gstvla.dacot.confidence import depth_agreement
from lerobot_gstvla.experiments.cot_success import auroc, first_thoughts, summarize

K = np.array([[100.0, 0, 32.0], [0, 100.0, 32.0], [0, 0, 1]])


def test_depth_agreement_by_hand():
    depth = np.full((64, 64), 1.0, np.float32)
    conf, r = depth_agreement((0.0, 0.0, 1.03), depth, K)  # 3 cm behind the surface it projects onto
    assert r == pytest.approx(0.03, abs=1e-6) and conf == pytest.approx(math.exp(-0.6), rel=1e-5)
    # (0.1, -0.05, 0.5) projects to u = 100 * 0.2 + 32 = 52, v = 22: a 0.6 m box there
    depth[18:27, 48:57] = 0.6
    conf, r = depth_agreement((0.1, -0.05, 0.5), depth, K)
    assert r == pytest.approx(0.1, abs=1e-6) and conf == pytest.approx(math.exp(-2.0), rel=1e-5)
    assert depth_agreement(None, depth, K) == (0.0, pytest.approx(math.nan, nan_ok=True))
    assert depth_agreement((0.0, 0.0, -1.0), depth, K)[0] == 0.0  # behind the camera
    assert depth_agreement((1.0, 0.0, 1.0), depth, K)[0] == 0.0  # u = 132: outside the image
    depth[:] = 0.0
    assert depth_agreement((0.0, 0.0, 1.0), depth, K)[0] == 0.0  # no valid depth there


def test_auroc_and_the_summary_by_hand():
    assert auroc(np.array([0.9, 0.8, 0.1]), np.array([True, False, False])) == 1.0
    assert auroc(np.array([0.5, 0.5]), np.array([True, False])) == 0.5
    assert math.isnan(auroc(np.array([0.5]), np.array([True])))
    episodes = [
        {"success": s, "c1_cm": e, "composite_accuracy": math.exp(-e / 5) if e == e else 0.0, "confidence": c}
        for s, e, c in ((True, 2.0, 0.8), (True, 4.0, 0.7), (False, 9.0, 0.2), (False, math.nan, 0.0))
    ]
    rows = {r["quantity"]: r["value"] for r in summarize(episodes)}
    assert rows["success when c1 error > 5 cm or no c1"] == "0 % of 2"
    assert rows["success when c1 error <= 5 cm"] == "100 % of 2"
    assert rows["median c1 error at reset (cm)"] == "4.0"
    assert rows["AUROC: low confidence predicts failure"] == "1.00"
    comp = np.array([math.exp(-0.4), math.exp(-0.8), math.exp(-1.8), 0.0])
    expected = np.corrcoef(comp, [1, 1, 0, 0])[0, 1]
    assert rows["Pearson: composite DA-CoT accuracy vs success"] == f"{expected:.2f}"


def test_first_thoughts_keeps_the_first_call_of_each_rollout(tmp_path):
    log = tmp_path / "cot.jsonl"
    lines = [
        {"rollout": 3, "row": 0, "call": 0, "text": "a"},
        {"rollout": 3, "row": 0, "call": 1, "text": "b"},
        {"rollout": 1, "row": 1, "call": 0, "text": "c"},
    ]
    log.write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    first = first_thoughts(log)
    assert [{r: e["text"] for r, e in roll.items()} for roll in first] == [{1: "c"}, {0: "a"}]
    log.write_text("{not json\n")
    with pytest.raises(ValueError, match=r"cot.jsonl:1"):
        first_thoughts(log)
    with pytest.raises(FileNotFoundError, match="--policy.cot_log"):
        first_thoughts(tmp_path / "missing.jsonl")


@pytest.mark.parametrize("task", ["pick_place", "pick_color"])
def test_true_centroid_projects_onto_the_target_object(task):
    pytest.importorskip("mujoco")
    from lerobot_gstvla.envs.fetch import GstvlaFetchEnv
    from lerobot_gstvla.experiments.cot_success import true_centroid

    env = GstvlaFetchEnv(task, observation_height=128, observation_width=128)
    try:
        c1 = true_centroid(env, seed=123)
        u, v = (env.intrinsics @ c1)[:2] / c1[2]
        seg = env.render_segmentation()
        assert seg[int(v), int(u)] == env.sim_state()["target_object"] + 1
    finally:
        env.close()
