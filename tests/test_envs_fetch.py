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

pytest.importorskip("mujoco")
pytest.importorskip("gymnasium_robotics")

from gstvla_contract_policy import save_contract_checkpoint  # noqa: E402  (tests/ is on sys.path)

from lerobot_gstvla.envs.configs import STATE_DIM, GstvlaFetchEnvConfig  # noqa: E402
from lerobot_gstvla.envs.experts import make_expert  # noqa: E402
from lerobot_gstvla.envs.fetch import GstvlaFetchEnv  # noqa: E402
from lerobot_gstvla.envs.poses import (  # noqa: E402
    camera_from_world,
    project,
    quat_to_mat,
)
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
