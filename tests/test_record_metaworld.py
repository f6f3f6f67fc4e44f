"""gstvla-record on Meta-World (its own scripted policies) and gstvla-annotate --locator=state: LeRobot's
layout with corner2's depth and K, successes only, resumable; DA-CoT targets from the recorded state."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("metaworld")

from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

from lerobot_gstvla.dacot.schema import SLICES  # noqa: E402
from lerobot_gstvla.data.depth import metric_depth  # noqa: E402
from lerobot_gstvla.data.poses import camera_from_world  # noqa: E402
from lerobot_gstvla.envs.configs import GstvlaMetaworldEnvConfig  # noqa: E402
from lerobot_gstvla.envs.metaworld import GstvlaMetaworldEnv  # noqa: E402
from lerobot_gstvla.scripts.record import RecordConfig, RecordDatasetConfig, record  # noqa: E402

TASKS = "reach-v3,drawer-close-v3"
SIZE = 48


def record_cfg(root: Path, episodes: int, **env) -> RecordConfig:
    return RecordConfig(
        env=GstvlaMetaworldEnvConfig(
            task=TASKS, observation_height=SIZE, observation_width=SIZE, render_profile="fast", **env
        ),
        dataset=RecordDatasetConfig(repo_id="local/mw", root=str(root), video=False),
        episodes=episodes,
        seed=40,
    )


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("mw") / "mw"
    record(record_cfg(root, 2))
    record(record_cfg(root, 3))  # resumed: one more episode, the task cycle goes on
    return root, LeRobotDataset("local/mw", root=root, depth_output_unit="m")


def test_recording_has_lerobots_layout_with_depth_and_k(recorded):
    root, ds = recorded
    assert ds.meta.total_episodes == 3 and ds.meta.fps == 80 and ds.meta.robot_type == "sawyer"
    f = ds.meta.features
    assert tuple(f["observation.images.corner2"]["shape"]) == (SIZE, SIZE, 3)
    assert f["observation.images.corner2_depth"]["info"]["is_depth_map"]
    assert f["observation.images.corner2_depth"]["info"]["depth_unit"] == "mm"  # uint16 mm, as a RealSense
    assert f["observation.state"]["names"] == ["eef.x", "eef.y", "eef.z", "gripper.opening"]
    assert tuple(f["action"]["shape"]) == (4,)
    tasks = [ds.meta.episodes[e]["tasks"][0] for e in range(3)]
    assert tasks == ["Reach a goal position", "Push and close a drawer", "Reach a goal position"]
    seeds = [int(ds[int(i)]["sim.seed"]) for i in ds.meta.episodes["dataset_from_index"]]
    assert seeds == [40, 41, 42]  # resumed without duplicates


def test_recorded_frames_equal_the_live_env(recorded):
    _, ds = recorded
    env = GstvlaMetaworldEnv("drawer-close-v3", SIZE, SIZE, "fast")
    try:
        obs, _ = env.reset(seed=41)
        start = int(ds.meta.episodes["dataset_from_index"][1])
        first = ds[start]
        stored, live = metric_depth(first["observation.images.corner2_depth"].numpy()), obs["depth.corner2"]
        assert np.array_equal(stored == 0, live == 0)
        assert np.abs(stored - live).max() <= 0.5e-3 + 1e-6  # millimetres, rounded
        np.testing.assert_array_equal(first["observation.intrinsics.corner2"].numpy(), env.intrinsics)
        rgb = (first["observation.images.corner2"].numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8)
        np.testing.assert_array_equal(rgb, obs["pixels"]["corner2"])
        np.testing.assert_allclose(first["observation.state"].numpy(), obs["agent_pos"], atol=1e-6)
        np.testing.assert_allclose(first["action"].numpy(), env.expert_action(), atol=1e-6)
        s = env.sim_state()
        np.testing.assert_allclose(first["sim.ee_pose"].numpy()[:3], s["tcp_pos"], atol=1e-6)
        np.testing.assert_allclose(first["sim.goal"].numpy(), s["goal"], atol=1e-6)
        np.testing.assert_allclose(
            first["sim.camera_extrinsics.corner2"].numpy(), s["world_from_camera"], atol=1e-6
        )
    finally:
        env.close()


def test_every_episode_ends_at_the_experts_success(recorded):
    _, ds = recorded
    ends = ds.meta.episodes["dataset_to_index"]
    task_of = {"Push and close a drawer": "drawer-close-v3", "Reach a goal position": "reach-v3"}
    for e in range(3):
        env = GstvlaMetaworldEnv(task_of[ds.meta.episodes[e]["tasks"][0]], SIZE, SIZE, "fast")
        try:
            env.reset(seed=40 + e)
            length = int(ends[e] - ds.meta.episodes["dataset_from_index"][e])
            for step in range(length):
                *_, info = env.step(env.expert_action())
                assert info["is_success"] == (step == length - 1)  # success on the last frame's action only
        finally:
            env.close()


def test_a_failing_expert_is_not_kept_and_the_error_says_so(tmp_path):
    cfg = record_cfg(tmp_path / "short", 1, episode_length=5)  # no expert finishes in 5 steps
    cfg.max_attempts = 2
    with pytest.raises(RuntimeError, match="only 0 successful episodes in 2 attempts"):
        record(cfg)


def test_refuses_what_meta_worlds_experts_do_not_record(tmp_path):
    cfg = record_cfg(tmp_path / "noise", 1)
    cfg.action_noise = 0.1
    with pytest.raises(ValueError, match=r"drop \['--action_noise'\]"):
        record(cfg)


def test_state_annotation_in_the_camera_frame(recorded, tmp_path):
    root, ds = recorded
    out = tmp_path / "annotated"
    cmd = [
        str(Path(sys.executable).parent / "gstvla-annotate"),
        "--dataset.repo_id=local/mw",
        f"--dataset.root={root}",
        f"--output_root={out}",
        "--camera=corner2",
        "--locator=state",
    ]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    # coverage per task: reach has no contact, so no c2 or c4
    assert "Reach a goal position (" in run.stdout and "Push and close a drawer (" in run.stdout
    reach_line = next(line for line in run.stdout.splitlines() if "Reach a goal position (" in line)
    assert "c1 100%" in reach_line and "c2 0%" in reach_line and "c4 0%" in reach_line
    ann = LeRobotDataset("local/mw", root=out)
    assert ann.meta.features["observation.dacot"]["info"]["frame"] == "corner2"
    start = int(ann.meta.episodes["dataset_from_index"][1])  # the drawer
    f = ann[start]
    T = f["sim.camera_extrinsics.corner2"].numpy().astype(np.float64)
    obj = f["sim.object_poses"].numpy().reshape(-1)[:3].astype(np.float64)
    vec, valid = f["observation.dacot"].numpy(), f["observation.dacot_valid"].numpy()
    np.testing.assert_allclose(vec[SLICES["centroid"]], camera_from_world(obj, T), atol=1e-5)
    goal = camera_from_world(f["sim.goal"].numpy().astype(np.float64), T)
    np.testing.assert_allclose(vec[SLICES["object_to_target"]], goal - camera_from_world(obj, T), atol=1e-5)
    for name in ("contact_offset", "approach_normal", "pre_grasp", "grasp", "retract"):
        assert valid[SLICES[name]].all(), name
    assert not valid[SLICES["object_to_table"]].any()
    np.testing.assert_allclose(np.linalg.norm(vec[SLICES["approach_normal"]]), 1.0, atol=1e-5)
