"""gstvla-visibility: the goal marker's pixels against a hand calculation, and the table's counts."""

import json
import math

import numpy as np
import pytest

pytest.importorskip("mujoco")

from lerobot_gstvla.data.poses import camera_from_world  # noqa: E402
from lerobot_gstvla.envs.configs import GstvlaFetchEnvConfig  # noqa: E402
from lerobot_gstvla.envs.fetch import GstvlaFetchEnv  # noqa: E402
from lerobot_gstvla.experiments.visibility import (  # noqa: E402
    ANY_CAMERA,
    VisibilityConfig,
    any_camera,
    count,
    eval_episodes,
    markdown,
    visibility,
)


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


@pytest.fixture(scope="module")
def two_cameras():
    e = GstvlaFetchEnv(
        "pick_place", observation_height=128, observation_width=128, cameras=("front", "wrist")
    )
    yield e
    e.close()


def test_each_camera_counts_the_goal_marker_it_shows(two_cameras):
    env = two_cameras
    env.reset(seed=0)
    T, K = env.world_from_camera("wrist"), env.camera_intrinsics["wrist"]
    # 0.15 m deep on the ray of pixel (u, v) = (64, 96), below the finger tips: f = 64 / tan(30 deg) = 110.85,
    # 32 px below the centre is theta = atan(32 / 110.85) = 16.1 deg off the axis, and a small sphere covers
    # pi (f r / z)^2 / cos(theta) = pi (110.85 * 0.02 / 0.15)^2 / 0.961 = 714 pixels
    z = 0.15
    goal = T[:3, :3] @ (z * np.linalg.solve(K.astype(np.float64), [64.0, 96.0, 1.0])) + T[:3, 3]
    put_goal(env, goal)
    v = env.visible_pixels("wrist")
    theta = math.atan(32 / K[1, 1])
    disc = math.pi * (K[1, 1] * 0.02 / z) ** 2 / math.cos(theta)
    assert abs(K[1, 1] - 64 / math.tan(math.radians(30))) < 1e-3
    assert v["target_in_frame"] == 1 and abs(v["target"] - disc) < 0.05 * disc, (v, disc)
    assert env.visible_pixels() == env.visible_pixels("front")  # the default: the first camera
    # 3 m above the table: out of both images; inside the table's box: in the front image (hidden by the
    # table top), below the bottom edge of the wrist camera's, which looks 45 deg ahead
    put_goal(env, [1.3, 0.75, 3.0])
    views = {cam: env.visible_pixels(cam) for cam in env.cameras}
    assert [views[c]["target_in_frame"] + views[c]["target"] for c in env.cameras] == [0, 0]
    assert any_camera(views)["target_in_frame"] == 0
    put_goal(env, [1.3, 0.75, 0.2])
    views = {cam: env.visible_pixels(cam) for cam in env.cameras}
    assert views["front"]["target_in_frame"] == 1 and views["wrist"]["target_in_frame"] == 0
    assert any_camera(views) == {"target": 0, "object": views["front"]["object"], "target_in_frame": 1}


def test_any_camera_shows_what_one_camera_shows():
    seen = [
        {
            "front": {"target": 40, "object": 90, "target_in_frame": 1},
            "wrist": {"target": 0, "object": 0, "target_in_frame": 0},
        },
        # hidden in the front image (below min_pixels), shown by the wrist camera
        {
            "front": {"target": 3, "object": 0, "target_in_frame": 1},
            "wrist": {"target": 12, "object": 30, "target_in_frame": 1},
        },
        # out of both frames
        {
            "front": {"target": 0, "object": 80, "target_in_frame": 0},
            "wrist": {"target": 0, "object": 0, "target_in_frame": 0},
        },
        # in the front frame but hidden, out of the wrist's
        {
            "front": {"target": 2, "object": 4, "target_in_frame": 1},
            "wrist": {"target": 0, "object": 0, "target_in_frame": 0},
        },
    ]
    row = count([any_camera(v) for v in seen], None, min_pixels=5, has_object=True)
    assert row == {
        "episodes": 4,
        "target_shown": 2,
        "target_out_of_frame": 1,
        "target_hidden_in_frame": 1,
        "object_shown": 3,
    }
    table = {"push": {cam: count([v[cam] for v in seen], None, 5, True) for cam in ("front", "wrist")}}
    table["push"][ANY_CAMERA] = row
    text = markdown(table)
    assert text.splitlines()[0].startswith("| task | camera | episodes | goal marker shown |")
    assert "| push | front | 4 | 1/4 (25 %) | 1/4 (25 %) | 2/4 (50 %) | 2/4 (50 %) |" in text
    assert "| push | wrist | 4 | 1/4 (25 %) | 3/4 (75 %) | 0/4 (0 %) | 1/4 (25 %) |" in text
    assert "| push | any camera | 4 | 2/4 (50 %) | 1/4 (25 %) | 1/4 (25 %) | 3/4 (75 %) |" in text


def test_the_visibility_table_of_two_cameras(tmp_path):
    env = GstvlaFetchEnvConfig(
        task="reach,pick_place", cameras=["front", "wrist"], observation_height=64, observation_width=64
    )
    out = tmp_path / "vis.json"
    table = visibility(VisibilityConfig(env=env, episodes=3, seed=0, out=str(out)))
    assert list(table) == ["reach", "pick_place"]
    for rows in table.values():
        assert list(rows) == ["front", "wrist", ANY_CAMERA]
        front, wrist, both = rows["front"], rows["wrist"], rows[ANY_CAMERA]
        assert all(r["episodes"] == 3 for r in rows.values())
        assert max(front["target_shown"], wrist["target_shown"]) <= both["target_shown"]
        assert both["target_shown"] <= front["target_shown"] + wrist["target_shown"]
        assert both["target_out_of_frame"] <= min(front["target_out_of_frame"], wrist["target_out_of_frame"])
    assert (
        table["reach"]["front"]["object_shown"] is None
        and table["pick_place"]["front"]["object_shown"] is not None
    )
    saved = json.loads(out.read_text())
    assert saved["cameras"] == ["front", "wrist"] and saved["visibility"] == table
    # one camera: the table of old, a row per task
    one = visibility(
        VisibilityConfig(
            env=GstvlaFetchEnvConfig(task="reach", observation_height=64, observation_width=64),
            episodes=3,
            seed=0,
        )
    )
    assert one == {"reach": table["reach"]["front"]}
