"""Fetch RGB-D tasks: camera geometry against hand calculations, expert success, and the real lerobot-eval."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from paths import REPO

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("gymnasium_robotics")

from gstvla_contract_policy import save_contract_checkpoint  # noqa: E402  (tests/ is on sys.path)

from lerobot_gstvla.data.poses import (  # noqa: E402
    camera_from_world,
    project,
    quat_to_mat,
)
from lerobot_gstvla.envs.configs import STATE_DIM, GstvlaFetchEnvConfig  # noqa: E402
from lerobot_gstvla.envs.experts import make_expert  # noqa: E402
from lerobot_gstvla.envs.fetch import GstvlaFetchEnv  # noqa: E402
from lerobot_gstvla.envs.tasks import TABLE_TOP_Z, TASKS  # noqa: E402
from lerobot_gstvla.model.geometry import backproject  # noqa: E402


@pytest.fixture(scope="module")
def color_env():
    env = GstvlaFetchEnv("pick_color")
    yield env
    env.close()


def ray_box_entry(direction: np.ndarray, centre: np.ndarray, R: np.ndarray, half: np.ndarray) -> float:
    """Distance t along a ray from the camera origin to where it enters an oriented box (slab method)."""
    o_local, d_local = R.T @ (-centre), R.T @ direction
    t1, t2 = (-half - o_local) / d_local, (half - o_local) / d_local
    t_near, t_far = np.minimum(t1, t2).max(), np.maximum(t1, t2).min()
    assert t_near <= t_far, "the ray misses the box"
    return float(t_near)


def test_env_intrinsics_match_hand_value():
    env = GstvlaFetchEnv("reach")  # external_camera_0: 43.3 deg, f = 112 / tan(21.65 deg)
    try:
        np.testing.assert_allclose(env.intrinsics, [[282.16, 0, 112], [0, 282.16, 112], [0, 0, 1]], atol=0.01)
        assert env.intrinsics.dtype == np.float32
    finally:
        env.close()


def test_camera_frame_is_opencv(color_env):
    color_env.reset(seed=0)
    T = color_env.world_from_camera()
    ahead = T[:3, 3] + 1.0 * T[:3, 2]  # 1 m along the optical axis
    np.testing.assert_allclose(camera_from_world(ahead, T), [0, 0, 1], atol=1e-9)
    # The table top is below the camera's centre line in the image: +y (down) in the camera frame.
    table_centre = camera_from_world(np.array([1.3, 0.75, TABLE_TOP_Z]), T)
    assert table_centre[1] > 0 and table_centre[2] > 0


def test_depth_at_projected_cube_centre_is_the_cube_surface(color_env):
    """Rendered depth at the pixel of each cube's centre = z of where that pixel's ray enters the cube."""
    checked = 0
    for seed in range(3):
        obs, _ = color_env.reset(seed=seed)
        depth, K = obs["depth.front"][0], obs["intrinsics.front"]
        seg = color_env.render_segmentation()
        s = color_env.sim_state()
        T = s["world_from_camera"]
        for i, pose in enumerate(s["object_poses"]):
            centre = camera_from_world(pose[:3], T)
            u, v = project(centre, K)
            row, col = int(v), int(u)
            if seg[row, col] != i + 1:
                continue  # occluded by the arm
            ray = np.linalg.solve(K.astype(np.float64), [col + 0.5, row + 0.5, 1.0])  # z = 1
            R = T[:3, :3].T @ quat_to_mat(pose[3:])
            surface_z = ray_box_entry(ray, centre, R, s["object_half_extents"][i])
            assert abs(depth[row, col] - surface_z) < 0.002, (seed, i, depth[row, col], surface_z)
            # The surface is 2-4.5 cm in front of the centre of a 5 cm cube seen from above at an angle.
            assert 0.02 < centre[2] - depth[row, col] < 0.045
            checked += 1
    assert checked >= 6


def test_table_pixel_backprojects_onto_table_plane():
    env = GstvlaFetchEnv("reach")  # no cubes; the front of the table is never occluded
    try:
        obs, _ = env.reset(seed=0)
        depth, K, T = obs["depth.front"][0], obs["intrinsics.front"], env.world_from_camera()
        points, _ = backproject(
            torch.from_numpy(depth.astype(np.float64))[None, None],
            torch.from_numpy(K.astype(np.float64))[None],
        )
        for x in (1.46, 1.50):
            for y in (0.55, 0.75, 0.95):
                u, v = project(camera_from_world(np.array([x, y, TABLE_TOP_Z]), T), K)
                row, col = int(v), int(u)
                p_cam = points[0, row, col].numpy()  # the centre of pixel (row, col) at its depth
                p_world = T[:3, :3] @ p_cam + T[:3, 3]
                assert abs(p_world[2] - TABLE_TOP_Z) < 0.0015, p_world
                assert np.linalg.norm(p_world[:2] - [x, y]) < 0.01, p_world
    finally:
        env.close()


def test_far_plane_is_invalid_not_huge(color_env):
    obs, _ = color_env.reset(seed=0)
    depth = obs["depth.front"][0]
    assert depth.max() < 3.0  # the whole scene is within 3 m; far-plane pixels are 0
    assert (depth[:20, :20] == 0).all()  # the top-left corner sees the sky


def test_state_is_the_gripper_in_the_camera_frame(color_env):
    obs, _ = color_env.reset(seed=1)
    s = color_env.sim_state()
    np.testing.assert_allclose(
        obs["agent_pos"][:3], camera_from_world(s["ee_pos"], s["world_from_camera"]), atol=1e-6
    )
    assert obs["agent_pos"].shape == (8,) and obs["agent_pos"].dtype == np.float32
    assert color_env.state_names[3:6] == ("ee_vx", "ee_vy", "ee_vz")


def test_state_velocity_is_the_gripper_motion_in_the_camera_frame_and_can_be_left_out():
    env, still = (GstvlaFetchEnv("reach", obs_type="agent_pos", state_velocity=v) for v in (True, False))
    try:
        for e in (env, still):
            e.reset(seed=1)
            for _ in range(3):  # +x in the world at full speed, fingers opening
                obs, *_ = e.step(np.array([1.0, 0.0, 0.0, 1.0]))
            if e is env:
                v, s = obs["agent_pos"], e.sim_state()
        p = obs["agent_pos"]
    finally:
        env.close()
        still.close()
    R = s["world_from_camera"][:3, :3]
    np.testing.assert_allclose(v[3:6], R.T @ s["ee_vel"], atol=1e-6)
    assert s["ee_vel"][0] > 0.1 and s["ee_vel"][0] > 5 * np.abs(s["ee_vel"][1:]).max()  # along +x
    assert v[6] == np.float32(s["gripper_width"]) and v[7] == np.float32(s["gripper_width_vel"])
    # without the velocities: the same positions, in the same order
    assert p.shape == (4,) and still.state_names == ("ee_x", "ee_y", "ee_z", "gripper_width")
    np.testing.assert_array_equal(p, v[[0, 1, 2, 6]])
    assert GstvlaFetchEnvConfig(task="reach").features["agent_pos"].shape == (8,)
    assert GstvlaFetchEnvConfig(task="reach", state_velocity=False).features["agent_pos"].shape == (4,)


def test_instruction_names_the_target_cube(color_env):
    colors = TASKS["pick_color"].scene.colors
    named = set()
    for seed in range(8):
        color_env.reset(seed=seed)
        target = colors[color_env.scene.target_object]
        assert color_env.task_description == f"pick up the {target} cube and place it on the purple target"
        named.add(target)
    assert named == set(colors)


def test_segmentation_labels_each_visible_cube(color_env):
    color_env.reset(seed=0)
    seg = color_env.render_segmentation()
    ids, counts = np.unique(seg, return_counts=True)
    assert set(ids) == {0, 1, 2, 3}
    assert (counts[1:] > 50).all()  # a 5 cm cube at ~1 m covers a few hundred pixels at 224 px


@pytest.fixture(scope="module")
def two_cameras():
    env = GstvlaFetchEnv(
        "pick_place", observation_height=64, observation_width=64, cameras=("front", "wrist")
    )
    yield env
    env.close()


def test_the_front_camera_and_the_physics_are_the_same_with_a_wrist_camera(two_cameras):
    """A camera has no mass: the front's renders, the state and the simulation match a front-only env's."""
    alone = GstvlaFetchEnv("pick_place", observation_height=64, observation_width=64)
    try:
        (a, _), (b, _) = alone.reset(seed=4), two_cameras.reset(seed=4)
        expert = make_expert("pick_place")
        for _ in range(6):
            for key in ("agent_pos", "depth.front", "intrinsics.front"):
                np.testing.assert_array_equal(a[key], b[key])
            np.testing.assert_array_equal(a["pixels"]["front"], b["pixels"]["front"])
            np.testing.assert_array_equal(alone.scene.data.qpos, two_cameras.scene.data.qpos)
            np.testing.assert_array_equal(
                alone.render_segmentation(), two_cameras.render_segmentation("front")
            )
            action = expert.act(alone.sim_state())
            a, b = alone.step(action)[0], two_cameras.step(action)[0]
        # one camera: the observation of old, no poses; two: every camera, each with its pose
        assert sorted(a) == ["agent_pos", "depth.front", "intrinsics.front", "pixels"]
        assert sorted(alone.observation_space) == sorted(a) and list(a["pixels"]) == ["front"]
        assert sorted(b) == [
            "agent_pos",
            "depth.front",
            "depth.wrist",
            "extrinsics.front",
            "extrinsics.wrist",
            "intrinsics.front",
            "intrinsics.wrist",
            "pixels",
        ]
        assert two_cameras.observation_space.contains(b) and list(b["pixels"]) == ["front", "wrist"]
        # render() gives the first camera's RGB
        np.testing.assert_array_equal(two_cameras.render(), b["pixels"]["front"])
    finally:
        alone.close()


def test_the_wrist_camera_rides_on_the_gripper(two_cameras):
    """The wrist camera's pose follows the gripper by a constant offset in the gripper's frame: 6 cm above
    the grip site and 8 cm behind it (towards the robot), looking 45 degrees down and forward."""
    obs, _ = two_cameras.reset(seed=0)
    front0, wrist0 = obs["extrinsics.front"], obs["extrinsics.wrist"].astype(np.float64)
    s0 = two_cameras.sim_state()
    # At rest Fetch holds the gripper pointing straight down (link x = world -z, y = world y, z = world x):
    # the camera is 8 cm behind (-x) and 6 cm above the grip site, its optical axis (cos 45, 0, -sin 45)
    # and the image's right along -y.
    np.testing.assert_allclose(wrist0[:3, 3] - s0["ee_pos"], [-0.08, 0.0, 0.06], atol=1e-3)
    np.testing.assert_allclose(wrist0[:3, 2], [np.sqrt(0.5), 0.0, -np.sqrt(0.5)], atol=2e-3)
    np.testing.assert_allclose(wrist0[:3, 0], [0.0, -1.0, 0.0], atol=2e-3)
    for _ in range(4):  # +x, -y and down at full speed, opening the fingers
        obs, *_ = two_cameras.step(np.array([1.0, -1.0, -0.5, 1.0]))
    s = two_cameras.sim_state()
    T = obs["extrinsics.wrist"].astype(np.float64)
    np.testing.assert_allclose(T, two_cameras.world_from_camera("wrist"), atol=1e-6)  # the pose, as float32
    np.testing.assert_array_equal(obs["extrinsics.front"], front0)  # the front camera is fixed
    moved = T[:3, 3] - wrist0[:3, 3]
    assert moved[0] > 0.05 and moved[1] < -0.05 and moved[2] < -0.02, moved  # with the gripper
    # Moving, the gripper tilts by a few degrees; in its own frame the offset stays: the camera at
    # (-0.04, 0, -0.08) in the link, the grip site at (0.02, 0, 0).
    R = quat_to_mat(s["ee_quat"])
    np.testing.assert_allclose(T[:3, 3], s["ee_pos"] + R @ [-0.06, 0.0, -0.08], atol=1e-6)
    R_link_cam = R.T @ T[:3, :3]  # the camera's axes in the link: right -y, optical axis (cos 45, 0, sin 45)
    np.testing.assert_allclose(R_link_cam[:, 0], [0.0, -1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(R_link_cam[:, 2], [np.sqrt(0.5), 0.0, np.sqrt(0.5)], atol=1e-6)
    assert np.linalg.norm(T[:3, 3] - s["ee_pos"] - [-0.08, 0.0, 0.06]) > 2e-3  # it did tilt
    # The point between the finger tips, (0.0385, 0, 0) in the link, is 0.0785 below and 0.08 ahead of the
    # camera along the link's x and z: 0.1121 m along the optical axis and 0.0011 m above it, which at 64 px
    # and fovy 60 deg (f = 32 / tan 30 deg = 55.43) is u = 32, v = 32 - 55.43 * 0.0011 / 0.1121 = 31.48.
    tip = s["ee_pos"] + R @ [0.0385 - 0.02, 0.0, 0.0]
    u, v = project(camera_from_world(tip, T), obs["intrinsics.wrist"])
    assert abs(u - 32) < 0.05 and abs(v - 31.48) < 0.05, (u, v)


def _table_geom(env) -> int:
    m = env.scene.model
    return int(np.flatnonzero(m.geom_bodyid == m.body("table0").id)[0])


def _bilinear(depth: np.ndarray, u: float, v: float) -> float:
    """Depth at the continuous pixel coordinate (u, v), from the four pixel centres around it."""
    x, y = u - 0.5, v - 0.5
    j, i = int(np.floor(x)), int(np.floor(y))
    a, b = x - j, y - i
    d = depth[i : i + 2, j : j + 2].astype(np.float64)
    return float((1 - b) * ((1 - a) * d[0, 0] + a * d[0, 1]) + b * ((1 - a) * d[1, 0] + a * d[1, 1]))


def test_a_table_point_seen_by_both_cameras_has_the_depth_of_both(two_cameras):
    """Front depth pixels on the table back-projected to the world (front K and pose) and projected into
    the wrist camera (its K and pose) land where the wrist's depth is their distance along its axis."""
    env = two_cameras
    obs, _ = env.reset(seed=0)
    for _ in range(2):  # move first: the wrist camera's pose is read after a step
        obs, *_ = env.step(np.array([0.0, 0.0, -0.6, 1.0]))
    table = _table_geom(env)
    ids = {cam: env._render_ids(cam) for cam in env.cameras}
    geom = int(mujoco.mjtObj.mjOBJ_GEOM)

    def on_table(cam, rows, cols):
        seg = ids[cam][rows, cols]
        return bool(((seg[..., 1] == geom) & (seg[..., 0] == table)).all())

    Kf, Tf = obs["intrinsics.front"].astype(np.float64), obs["extrinsics.front"].astype(np.float64)
    Kw, Tw = obs["intrinsics.wrist"].astype(np.float64), obs["extrinsics.wrist"].astype(np.float64)
    ee = env.sim_state()["ee_pos"]
    checked = 0
    for ahead in (0.08, 0.12, 0.16):  # table points ahead of the gripper (+x), left and right of it
        for side in (-0.04, 0.0, 0.04):
            point = np.array([ee[0] + ahead, ee[1] + side, TABLE_TOP_Z])
            u, v = project(camera_from_world(point, Tf), Kf)
            row, col = int(v), int(u)
            assert on_table("front", row, col), (ahead, side)
            z = obs["depth.front"][0, row, col]
            p_world = Tf[:3, :3] @ (z * np.linalg.solve(Kf, [col + 0.5, row + 0.5, 1.0])) + Tf[:3, 3]
            assert abs(p_world[2] - TABLE_TOP_Z) < 2e-3, p_world  # the front depth is the table's
            p_wrist = camera_from_world(p_world, Tw)
            uw, vw = project(p_wrist, Kw)
            j, i = int(np.floor(uw - 0.5)), int(np.floor(vw - 0.5))
            assert 0 <= j < 63 and 0 <= i < 63, (uw, vw)
            assert on_table("wrist", slice(i, i + 2), slice(j, j + 2)), (ahead, side)  # not a finger
            # within 1 mm (measured: under 0.04 mm at 22-28 cm)
            assert abs(_bilinear(obs["depth.wrist"][0], uw, vw) - p_wrist[2]) < 1e-3, (ahead, side)
            checked += 1
    assert checked == 9


def test_env_config_features_for_front_and_wrist():
    cfg = GstvlaFetchEnvConfig(
        task="pick_place", cameras=["front", "wrist"], observation_height=64, observation_width=64
    )
    f = {k: (v.type.name, v.shape) for k, v in cfg.features.items()}
    assert f == {
        "action": ("ACTION", (4,)),
        "agent_pos": ("STATE", (8,)),
        "pixels/front": ("VISUAL", (64, 64, 3)),
        "depth.front": ("VISUAL", (64, 64, 1)),
        "intrinsics.front": ("STATE", (3, 3)),
        "extrinsics.front": ("STATE", (4, 4)),
        "pixels/wrist": ("VISUAL", (64, 64, 3)),
        "depth.wrist": ("VISUAL", (64, 64, 1)),
        "intrinsics.wrist": ("STATE", (3, 3)),
        "extrinsics.wrist": ("STATE", (4, 4)),
    }
    assert cfg.features_map == {
        "action": "action",
        "agent_pos": "observation.state",
        "pixels/front": "observation.images.front",
        "depth.front": "observation.depth.front",
        "intrinsics.front": "observation.intrinsics.front",
        "extrinsics.front": "observation.extrinsics.front",
        "pixels/wrist": "observation.images.wrist",
        "depth.wrist": "observation.depth.wrist",
        "intrinsics.wrist": "observation.intrinsics.wrist",
        "extrinsics.wrist": "observation.extrinsics.wrist",
    }
    sim = cfg.sim_settings()
    assert sim["features"] == {
        "observation.images.front": [64, 64, 3],
        "observation.depth.front": [1, 64, 64],
        "observation.intrinsics.front": [3, 3],
        "observation.extrinsics.front": [4, 4],
        "observation.images.wrist": [64, 64, 3],
        "observation.depth.wrist": [1, 64, 64],
        "observation.intrinsics.wrist": [3, 3],
        "observation.extrinsics.wrist": [4, 4],
        "observation.state": [8],
        "action": [4],
    }
    assert sim["kwargs"]["make_env_kwargs"]["cameras"] == ["front", "wrist"]
    # one camera: the features of old, no poses
    one = GstvlaFetchEnvConfig(task="pick_place", observation_height=64, observation_width=64)
    assert one.cameras == ["front"]
    assert sorted(one.features) == ["action", "agent_pos", "depth.front", "intrinsics.front", "pixels/front"]
    assert sorted(one.features_map) == [
        "action",
        "agent_pos",
        "depth.front",
        "intrinsics.front",
        "pixels/front",
    ]
    assert sorted(one.sim_settings()["features"]) == [
        "action",
        "observation.depth.front",
        "observation.images.front",
        "observation.intrinsics.front",
        "observation.state",
    ]


def test_the_side_camera_is_fixed_beside_the_table_and_the_goal_can_be_drawn_as_the_success_ball():
    """The side camera: at world (1.3, -0.15, 1.0), its optical axis (OpenCV z) along (0, 0.9, -0.5)
    normalised, image right along world +x, the same pose after the arm moves. A goal marker of 5 cm
    radius shows (2.5)^2 = 6.25 x the pixels of the 2 cm one where nothing hides it (here within 15 %,
    the discs are a few dozen pixels), and success keeps its 5 cm threshold."""
    env = GstvlaFetchEnv("reach", observation_height=128, observation_width=128, cameras=("front", "side"))
    big = GstvlaFetchEnv(
        "reach",
        observation_height=128,
        observation_width=128,
        cameras=("front", "side"),
        goal_marker_radius=0.05,
    )
    try:
        obs, _ = env.reset(seed=1)
        T = obs["extrinsics.side"].astype(np.float64)
        np.testing.assert_allclose(T[:3, 3], [1.3, -0.15, 1.0], atol=1e-6)
        np.testing.assert_allclose(T[:3, 2], np.array([0, 0.9, -0.5]) / np.hypot(0.9, 0.5), atol=1e-5)
        np.testing.assert_allclose(T[:3, 0], [1, 0, 0], atol=1e-6)
        obs, *_ = env.step(np.array([0.5, 0.5, 0.5, 1.0]))
        np.testing.assert_allclose(obs["extrinsics.side"], T, atol=1e-6)
        big.reset(seed=2)  # a reset where the arm hides neither marker from the side camera
        env.reset(seed=2)
        small_px, big_px = env.visible_pixels("side")["target"], big.visible_pixels("side")["target"]
        assert small_px > 20 and 0.85 * 6.25 < big_px / small_px < 1.15 * 6.25, (small_px, big_px)
        assert big.scene.distance_threshold == env.scene.distance_threshold == 0.05
    finally:
        env.close()
        big.close()
    with pytest.raises(ValueError, match="goal_marker_radius=0.08"):
        GstvlaFetchEnv("reach", obs_type="agent_pos", goal_marker_radius=0.08)


@pytest.mark.parametrize(
    ("cameras", "message"),
    [
        (
            ["front", "top", "left"],
            r"unknown camera\(s\) \['top', 'left'\]; the Fetch scene has \['front', 'wrist', 'side'\]",
        ),
        (["wrist", "front"], "the first camera is the reference frame of the state"),
        (["front", "front"], "each once"),
    ],
)
def test_unknown_or_misordered_cameras_are_refused(cameras, message):
    with pytest.raises(ValueError, match=f"--env.cameras=.*{message}"):
        GstvlaFetchEnvConfig(cameras=cameras)
    with pytest.raises(ValueError, match=message):
        GstvlaFetchEnv("reach", obs_type="agent_pos", cameras=cameras)


@pytest.mark.parametrize("task", sorted(TASKS))
def test_expert_succeeds_on_95_percent_of_20_seeds(task):
    env = GstvlaFetchEnv(task, obs_type="agent_pos")
    successes = 0
    try:
        for seed in range(20):
            env.reset(seed=seed)
            expert = make_expert(task)
            for _ in range(env._max_episode_steps):
                _, _, terminated, truncated, info = env.step(expert.act(env.sim_state()))
                if terminated or truncated:
                    break
            successes += info["is_success"]
    finally:
        env.close()
    assert successes >= 19, f"{task}: {successes}/20"


def test_lerobot_eval_runs_every_task_with_batched_envs(tmp_path):
    """The real lerobot-eval CLI, with the test-only gstvla_contract policy that checks the RGB-D keys."""
    out = tmp_path / "eval"
    env = dict(os.environ, MUJOCO_GL="egl", HF_HUB_OFFLINE="1", PYTHONPATH=str(REPO / "tests"))
    cmd = [
        str(Path(sys.executable).parent / "lerobot-eval"),
        f"--policy.path={save_contract_checkpoint(tmp_path / 'policy', 'front', 224, 224, STATE_DIM, 4)}",
        "--env.discover_packages_path=gstvla_contract_policy",
        "--env.type=gstvla_fetch",
        f"--env.task={','.join(sorted(TASKS))}",
        "--env.episode_length=3",
        "--eval.n_episodes=2",
        "--eval.batch_size=2",
        "--eval.use_async_envs=false",
        f"--output_dir={out}",
    ]
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    info = json.loads((out / "eval_info.json").read_text())
    assert sorted(info["per_group"]) == sorted(TASKS)
    assert all(g["n_episodes"] == 2 for g in info["per_group"].values())
    assert info["overall"]["n_episodes"] == 2 * len(TASKS)
