"""gstvla-visibility: the goal marker's pixels against a hand calculation, and the table's counts."""

import json
import math

import numpy as np
import pytest

pytest.importorskip("mujoco")

from lerobot_gstvla.envs.fetch import GstvlaFetchEnv  # noqa: E402
from lerobot_gstvla.envs.poses import camera_from_world  # noqa: E402
from lerobot_gstvla.experiments.visibility import count, eval_episodes, markdown  # noqa: E402


@pytest.fixture(scope="module")
def env():
    e = GstvlaFetchEnv("pick_place")  # 224 px: fx = fy = 282.16 (test_geometry)
    yield e
    e.close()


def put_goal(env, goal):
    env.scene.goal = np.asarray(goal, dtype=np.float64)
    env.scene.place_target_marker()
    return env.visible_pixels()


def test_the_goal_marker_covers_its_projected_disc_and_vanishes_out_of_frame_or_behind(env):
    env.reset(seed=0)
    T = env.world_from_camera()
    # 0.6 m along the optical axis, in free air in front of the robot: the 2 cm sphere projects to a disc
    # of radius f r / z = 282.16 * 0.02 / 0.6 = 9.4 px, about pi 9.4^2 = 278 pixels
    goal = T[:3, 3] + 0.6 * T[:3, 2]
    z = camera_from_world(goal, T)[2]
    assert z == pytest.approx(0.6, abs=1e-6)
    v = put_goal(env, goal)
    disc = math.pi * (282.16 * 0.02 / 0.6) ** 2
    assert v["target_in_frame"] == 1 and abs(v["target"] - disc) < 0.05 * disc  # 276 rendered
    assert v["object"] > 50  # the red cube on the table, a few hundred pixels at 224 px
    # 3 m above the table: above the image's top edge
    v = put_goal(env, [1.3, 0.75, 3.0])
    assert v == {"target": 0, "object": v["object"], "target_in_frame": 0}
    # inside the table's box (centre z = 0.2): in the image, hidden by the table top
    v = put_goal(env, [1.3, 0.75, 0.2])
    assert v["target"] == 0 and v["target_in_frame"] == 1


def test_the_table_counts_episodes_and_splits_successes(tmp_path):
    seen = [
        {"target": 40, "object": 90, "target_in_frame": 1},
        {"target": 3, "object": 0, "target_in_frame": 1},  # below min_pixels: hidden in frame
        {"target": 0, "object": 80, "target_in_frame": 0},  # out of frame
        {"target": 12, "object": 4, "target_in_frame": 1},
    ]
    row = count(seen, [True, True, False, False], min_pixels=5, has_object=True)
    assert row == {
        "episodes": 4,
        "target_shown": 2,
        "target_out_of_frame": 1,
        "target_hidden_in_frame": 1,
        "object_shown": 2,
        "success_target_shown": [1, 2],
        "success_target_hidden": [1, 2],
    }
    assert count(seen, None, 5, has_object=False)["object_shown"] is None
    text = markdown({"push": row})
    assert "| push | 4 | 2/4 (50 %) | 1/4 (25 %) | 1/4 (25 %) | 2/4 (50 %) | 1/2 | 1/2 |" in text
    info = {
        "per_task": [
            {
                "task_group": "reach",
                "task_id": 0,
                "metrics": {"per_episode": [{"seed": 7, "success": True}, {"seed": 8, "success": False}]},
            }
        ]
    }
    path = tmp_path / "eval_info.json"
    path.write_text(json.dumps(info))
    assert eval_episodes(str(path)) == {"reach": [(7, True), (8, False)]}
