"""LIBERO with depth: the image flip keeps K and depth consistent with the image; lerobot-eval runs."""

import json
import os
import subprocess
import sys
from pathlib import Path

import libero.libero  # noqa: E402,F401  (installed by `make setup`: requirements/libero-nodeps.txt)
import numpy as np
import pytest
from gstvla_contract_policy import save_contract_checkpoint  # noqa: E402  (tests/ is on sys.path)
from paths import REPO

from lerobot_gstvla.data.poses import camera_from_world, project  # noqa: E402
from lerobot_gstvla.envs.libero import libero_intrinsics  # noqa: E402


@pytest.fixture(scope="module")
def libero_env():
    from lerobot.sim.integrations.libero import _get_suite

    from lerobot_gstvla.envs.libero import GstvlaLiberoEnv

    suite = _get_suite("libero_object")
    env = GstvlaLiberoEnv(suite, 0, "libero_object", observation_height=128, observation_width=128)
    obs, _ = env.reset(seed=0)
    yield env, obs
    env.close()


def test_mirrored_intrinsics_project_to_the_mirrored_column():
    K_up = libero_intrinsics(45.0, 128, 128, "upright")
    K_lr = libero_intrinsics(45.0, 128, 128, "lerobot")
    f = 64 / np.tan(np.deg2rad(22.5))  # 154.51 px, as robosuite's get_camera_intrinsic_matrix gives
    np.testing.assert_allclose(K_up, [[f, 0, 64], [0, f, 64], [0, 0, 1]], rtol=1e-6)
    p = np.array([0.1, -0.05, 1.2])
    (u_up, v_up), (u_lr, v_lr) = project(p, K_up), project(p, K_lr)
    assert abs(u_lr - (128 - u_up)) < 1e-9 and abs(v_lr - v_up) < 1e-9


def test_image_is_the_hub_orientation(libero_env):
    env, obs = libero_env
    raw = env._env.env._get_observations()
    np.testing.assert_array_equal(obs["pixels"]["image"], raw["agentview_image"][::-1, ::-1])


def test_depth_at_projected_objects_is_their_surface(libero_env):
    """Through the mirrored K, every object's centre lands on a pixel whose depth is just in front of it."""
    env, obs = libero_env
    depth, K, T = obs["depth.image"][0], obs["intrinsics.image"], env.world_from_camera()
    raw = env._env.env._get_observations()
    names = [k for k in raw if k.endswith("_pos") and "_to_" not in k and not k.startswith("robot0")]
    gaps = []
    for name in names:
        centre = camera_from_world(raw[name], T)
        u, v = project(centre, K)
        gaps.append(centre[2] - depth[int(v), int(u)])
    assert len(gaps) == 7  # libero_object task 0: soup, basket and five distractors
    assert all(0.0 < g < 0.1 for g in gaps), gaps  # surfaces 0-10 cm in front of the centres
    assert depth.max() < 5.0 and (depth > 0).all()  # the room is closed: every pixel hits something


def test_state_is_lerobots_libero_state(libero_env):
    env, obs = libero_env
    raw = env._env.env._get_observations()
    np.testing.assert_allclose(obs["agent_pos"][:3], raw["robot0_eef_pos"], atol=1e-6)
    np.testing.assert_allclose(obs["agent_pos"][6:], raw["robot0_gripper_qpos"], atol=1e-6)
    # The gripper points down: a rotation of about pi about a horizontal axis.
    assert abs(np.linalg.norm(obs["agent_pos"][3:6]) - np.pi) < 0.2


def test_lerobot_eval_runs_a_libero_task(tmp_path):
    out = tmp_path / "eval"
    env = dict(os.environ, MUJOCO_GL="egl", HF_HUB_OFFLINE="1", PYTHONPATH=str(REPO / "tests"))
    cmd = [
        str(Path(sys.executable).parent / "lerobot-eval"),
        f"--policy.path={save_contract_checkpoint(tmp_path / 'policy', 'image', 128, 128, 8, 7)}",
        "--env.discover_packages_path=gstvla_contract_policy",
        "--env.type=gstvla_libero",
        "--env.task=libero_object",
        "--env.task_ids=[0]",
        "--env.episode_length=3",
        "--env.observation_height=128",
        "--env.observation_width=128",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        f"--output_dir={out}",
    ]
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=400)
    assert run.returncode == 0, run.stderr[-3000:]
    info = json.loads((out / "eval_info.json").read_text())
    assert info["per_group"]["libero_object"]["n_episodes"] == 1
