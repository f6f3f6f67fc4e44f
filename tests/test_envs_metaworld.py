"""Meta-World with depth: LeRobot's own frames, depth against MuJoCo's ray casts, K and pose by hand,
the task names and groups of LeRobot's config, episodes and the real lerobot-eval."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from paths import REPO

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("metaworld")

from gstvla_contract_policy import save_contract_checkpoint  # noqa: E402  (tests/ is on sys.path)
from lerobot.sim.integrations.metaworld import MetaworldEnv  # noqa: E402

from lerobot_gstvla.envs.configs import GstvlaMetaworldEnvConfig  # noqa: E402
from lerobot_gstvla.envs.metaworld import GstvlaMetaworldEnv  # noqa: E402
from lerobot_gstvla.envs.metaworld_tasks import MT10, resolve, tasks_of  # noqa: E402


@pytest.fixture(scope="module")
def door():
    env = GstvlaMetaworldEnv("door-open-v3", 96, 128)  # H 96, W 128: a non-square image
    env.reset(seed=1003)
    yield env
    env.close()


@pytest.mark.parametrize("task", ["reach-v3", "drawer-close-v3"])
def test_rgb_equals_lerobots_own_env_frame(task):
    """The same task and seed give LeRobot's frame pixel for pixel, at reset and after the same actions."""
    ours, theirs = GstvlaMetaworldEnv(task), MetaworldEnv(task, obs_type="pixels_agent_pos")
    try:
        o, _ = ours.reset(seed=1007)
        t, _ = theirs.reset(seed=1007)
        assert np.array_equal(o["pixels"]["corner2"], t["pixels"])
        np.testing.assert_array_equal(o["agent_pos"], t["agent_pos"])
        for _ in range(3):
            action = ours.expert_action()
            o, *_ = ours.step(action)
            t, *_ = theirs.step(action)
        assert o["pixels"]["corner2"].shape == (480, 480, 3)
        assert np.array_equal(o["pixels"]["corner2"], t["pixels"])
        assert ours.task_description == theirs.task_description
    finally:
        ours.close()
        theirs.close()


def test_intrinsics_and_pose_by_hand(door):
    # fovy 60 degrees, vertical: fy = (H / 2) / tan(30 deg) = 48 / 0.57735 = 83.138; centred, square pixels
    np.testing.assert_allclose(door.intrinsics, [[83.138, 0, 64], [0, 83.138, 48], [0, 0, 1]], atol=1e-3)
    T = door.world_from_camera()
    np.testing.assert_allclose(T[:3, 3], [0.75, 0.075, 0.7], atol=1e-12)  # LeRobot moves corner2 here
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert math.isclose(np.linalg.det(R), 1.0, abs_tol=1e-9)
    mj = door._env.data.cam_xmat[door._cam_id].reshape(3, 3)
    # OpenCV forward is MuJoCo's -z and down its -y; the 180-degree flip turns right and down around, so
    # the flipped image's right is MuJoCo's -x and its down MuJoCo's +y
    np.testing.assert_allclose(R[:, 2], -mj[:, 2], atol=1e-12)
    np.testing.assert_allclose(R[:, 0], -mj[:, 0], atol=1e-12)
    np.testing.assert_allclose(R[:, 1], mj[:, 1], atol=1e-12)


def ray_cast_errors(env: GstvlaMetaworldEnv, depth: np.ndarray, pixels) -> np.ndarray:
    """|z-depth - mj_ray's| at the centres of ``pixels`` (row, column) with a return."""
    T, K = env.world_from_camera(), env.intrinsics
    m, d = env._env.model, env._env.data
    visible = np.array([1, 1, 1, 0, 0, 0], dtype=np.uint8)  # the geom groups MuJoCo renders by default
    geom = np.zeros(1, dtype=np.int32)
    errors = []
    for i, j in pixels:
        if depth[i, j] == 0:
            continue
        ray = np.linalg.inv(K) @ [j + 0.5, i + 0.5, 1.0]  # z = 1 in the camera frame
        direction = T[:3, :3] @ (ray / np.linalg.norm(ray))
        dist = mujoco.mj_ray(m, d, T[:3, 3], direction, visible, 1, -1, geom)
        if dist >= 0:
            errors.append(abs(dist / np.linalg.norm(ray) - depth[i, j]))  # along the unit ray -> z-depth
    return np.array(errors)


def test_depth_equals_mujocos_ray_casts(door):
    """z-depth of random pixels on the table, the door and the arm against mj_ray through their centres."""
    depth = door.reset(seed=1003)[0]["depth.corner2"][0]
    rng = np.random.default_rng(0)
    errors = ray_cast_errors(
        door, depth, zip(rng.integers(0, 96, 120), rng.integers(0, 128, 120), strict=True)
    )
    assert len(errors) > 60
    assert np.percentile(errors, 99) < 1e-3, np.percentile(errors, [50, 90, 99])


def test_background_is_invalid_and_depth_is_metric():
    env = GstvlaMetaworldEnv("reach-v3", 64, 64, "fast")
    try:
        obs, _ = env.reset(seed=0)
        depth = obs["depth.corner2"]
        assert depth.shape == (1, 64, 64) and depth.dtype == np.float32
        valid = depth[depth > 0]
        assert 0.2 < (depth == 0).mean() < 0.5  # the sky beyond the table (about 80 m): no return
        assert valid.min() > 0.3 and valid.max() < 10.0  # the nearest surface to the camera, metres
    finally:
        env.close()


@pytest.mark.parametrize("profile", ["lerobot", "fast"])
def test_depth_of_every_profile_is_exact_at_low_resolution(profile):
    """At 64 px every third pixel: both profiles' depth equals the ray casts (the lerobot profile's from a
    pass without multisampling, whose resolved depth would be off by centimetres at edges)."""
    env = GstvlaMetaworldEnv("push-v3", 64, 64, profile)
    try:
        depth = env.reset(seed=3)[0]["depth.corner2"][0]
        errors = ray_cast_errors(env, depth, [(i, j) for i in range(0, 64, 3) for j in range(0, 64, 3)])
        assert len(errors) > 300 and np.percentile(errors, 99) < 1e-3, np.percentile(errors, [50, 90, 99])
    finally:
        env.close()


def test_fast_profile_keeps_geometry_and_changes_only_shading():
    a, b = GstvlaMetaworldEnv("push-v3", 64, 64), GstvlaMetaworldEnv("push-v3", 64, 64, "fast")
    try:
        oa, _ = a.reset(seed=3)
        ob, _ = b.reset(seed=3)
        assert not np.array_equal(oa["pixels"]["corner2"], ob["pixels"]["corner2"])
        np.testing.assert_allclose(oa["depth.corner2"], ob["depth.corner2"], atol=1e-4)
        mean_diff = np.abs(oa["pixels"]["corner2"].astype(int) - ob["pixels"]["corner2"]).mean()
        assert mean_diff < 20
    finally:
        a.close()
        b.close()


def test_expert_succeeds_and_success_ends_the_episode():
    env = GstvlaMetaworldEnv("reach-v3", 32, 32, "fast")
    try:
        env.reset(seed=5)
        steps, terminated = 0, False
        while not terminated and steps < 500:
            _, reward, terminated, truncated, info = env.step(env.expert_action())
            steps += 1
        assert info["is_success"] and terminated and not truncated and steps < 100
        assert env._max_episode_steps == 500 and env.metadata["render_fps"] == 80
    finally:
        env.close()


def test_tasks_and_groups_come_from_lerobots_config():
    import metaworld.env_dict

    assert list(MT10) == list(metaworld.env_dict.MT10_V3)
    assert {g: len(t) for g, t in resolve("easy,medium,hard,very_hard").items()} == {
        "easy": 28,
        "medium": 11,
        "hard": 6,
        "very_hard": 5,
    }
    assert resolve("metaworld-push-v3,reach-v3") == {"push-v3": ["push-v3"], "reach-v3": ["reach-v3"]}
    assert tasks_of("mt10,reach-v3") == list(MT10)  # each task once
    with pytest.raises(ValueError, match="'pushh-v3' is neither a Meta-World task nor a group"):
        GstvlaMetaworldEnvConfig(task="pushh-v3")
    with pytest.raises(ValueError, match="render_profile"):
        GstvlaMetaworldEnvConfig(render_profile="pretty")


def test_config_declares_rgbd_features():
    cfg = GstvlaMetaworldEnvConfig(task="mt10", observation_height=96, observation_width=128)
    assert cfg.features["pixels/corner2"].shape == (96, 128, 3)
    assert cfg.features["depth.corner2"].shape == (96, 128, 1)
    assert cfg.features["agent_pos"].shape == (4,) and cfg.fps == 80
    assert cfg.features_map["depth.corner2"] == "observation.depth.corner2"
    settings = cfg.sim_settings()
    assert settings["features"]["observation.images.corner2"] == [96, 128, 3]
    assert settings["kwargs"]["make_env_kwargs"]["groups"] == {"mt10": list(MT10)}


def test_lerobot_eval_runs_metaworld_with_depth(tmp_path):
    """The real lerobot-eval CLI with the test-only policy that checks the RGB-D keys: one group of two
    tasks, per-task results."""
    out = tmp_path / "eval"
    env = dict(os.environ, MUJOCO_GL="egl", HF_HUB_OFFLINE="1", PYTHONPATH=str(REPO / "tests"))
    cmd = [
        str(Path(sys.executable).parent / "lerobot-eval"),
        f"--policy.path={save_contract_checkpoint(tmp_path / 'policy', 'corner2', 64, 64, 4, 4)}",
        "--env.discover_packages_path=gstvla_contract_policy",
        "--env.type=gstvla_metaworld",
        "--env.task=reach-v3,drawer-close-v3",
        "--env.observation_height=64",
        "--env.observation_width=64",
        "--env.render_profile=fast",
        "--env.episode_length=3",
        "--eval.n_episodes=2",
        "--eval.batch_size=2",
        "--eval.use_async_envs=false",
        f"--output_dir={out}",
    ]
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    info = json.loads((out / "eval_info.json").read_text())
    assert sorted(info["per_group"]) == ["drawer-close-v3", "reach-v3"]
    assert all(g["n_episodes"] == 2 for g in info["per_group"].values())
    assert [len(t["metrics"]["successes"]) for t in info["per_task"]] == [2, 2]
