"""gstvla-record: the dataset it writes reloads with metric depth, K and ground truth; restarts resume."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

pytest.importorskip("mujoco")

from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

from lerobot_gstvla.data.depth import metric_depth  # noqa: E402
from lerobot_gstvla.envs.configs import GstvlaFetchEnvConfig  # noqa: E402
from lerobot_gstvla.envs.fetch import GstvlaFetchEnv  # noqa: E402
from lerobot_gstvla.scripts.record import PROGRESS_FILE, RecordConfig, RecordDatasetConfig, record  # noqa: E402


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "fetch_pick_color"
    cfg = RecordConfig(
        env=GstvlaFetchEnvConfig(task="pick_color", observation_height=96, observation_width=128),
        dataset=RecordDatasetConfig(repo_id="local/fetch_pick_color", root=str(root)),
        episodes=2,
        seed=7,
    )
    record(cfg)
    return cfg, LeRobotDataset("local/fetch_pick_color", root=root, depth_output_unit="m")


def test_dataset_reloads_with_metric_depth_and_intrinsics(recorded):
    cfg, ds = recorded
    assert ds.meta.total_episodes == 2
    info = ds.meta.features["observation.images.front_depth"]["info"]
    # as LeRobot's recorder writes a RealSense: uint16 millimetres in its 12-bit depth video
    assert info["is_depth_map"] and info["depth_unit"] == "mm" and info["video.pix_fmt"] == "gray12le"
    env = GstvlaFetchEnv("pick_color", observation_height=96, observation_width=128)
    try:
        obs, _ = env.reset(seed=7)
        first = ds[0]
        # The live render to the millimetre and the codec's log step (1.5 mm at 1 m, (d + 3.5 m) x 3.3e-4):
        # invalid pixels stay invalid (0 once LeRobot's decoded 0.01 m is read as invalid), no new ones.
        stored, live = metric_depth(first["observation.images.front_depth"].numpy()), obs["depth.front"]
        assert np.array_equal(stored == 0, live == 0) and (live > 0).mean() > 0.5
        assert np.abs(stored - live).max() < 0.5e-3 + 0.5 * (live.max() + 3.5) * 3.3e-4
        np.testing.assert_array_equal(first["observation.intrinsics.front"].numpy(), env.intrinsics)
        assert first["task"] == env.task_description
        np.testing.assert_array_equal(first["sim.segmentation.front"].numpy(), env.render_segmentation())
    finally:
        env.close()
    assert first["observation.images.front"].shape == (3, 96, 128)
    assert first["observation.images.front_depth"].shape == (1, 96, 128)
    # K of a 96 px high image of the 43.3 deg camera: f = 48 / tan(21.65 deg).
    assert abs(first["observation.intrinsics.front"][0, 0].item() - 48 / np.tan(np.deg2rad(21.65))) < 1e-3


def test_ground_truth_keys_are_not_policy_inputs(recorded):
    _, ds = recorded
    sim = {k for k in ds.meta.features if k.startswith("sim.")}
    assert sim == {
        "sim.ee_pose",
        "sim.camera_extrinsics.front",
        "sim.object_poses",
        "sim.object_half_extents",
        "sim.object_valid",
        "sim.target_object",
        "sim.goal",
        "sim.gripper_open",
        "sim.expert_phase",
        "sim.seed",
        "sim.segmentation.front",
    }
    assert ds.meta.camera_keys == ["observation.images.front", "observation.images.front_depth"]


CAMS = ("front", "wrist")


@pytest.fixture(scope="module")
def recorded_two_cameras(tmp_path_factory):
    """Two short pick_place episodes (6 frames each, kept though unfinished) with the front and wrist cameras."""
    root = tmp_path_factory.mktemp("ds") / "fetch_two_cameras"
    cfg = RecordConfig(
        env=GstvlaFetchEnvConfig(
            task="pick_place",
            observation_height=64,
            observation_width=64,
            episode_length=6,
            cameras=list(CAMS),
        ),
        dataset=RecordDatasetConfig(repo_id="local/fetch_two_cameras", root=str(root)),
        episodes=2,
        seed=3,
        keep_failed=True,
    )
    record(cfg)
    return cfg, LeRobotDataset("local/fetch_two_cameras", root=root, depth_output_unit="m")


def test_a_two_camera_recording_has_every_cameras_keys(recorded_two_cameras):
    cfg, ds = recorded_two_cameras
    assert ds.meta.total_episodes == 2 and ds.meta.total_frames == 12
    feats = ds.meta.features
    pose = {"dtype": "float32", "shape": (4, 4)}
    for cam in CAMS:
        assert {k: feats[f"observation.images.{cam}"][k] for k in ("dtype", "shape")} == {
            "dtype": "video",
            "shape": (64, 64, 3),
        }
        depth = feats[f"observation.images.{cam}_depth"]
        # LeRobot's depth layout, as for the front camera: uint16 millimetres in its 12-bit depth video
        assert depth["dtype"] == "video" and depth["shape"] == (64, 64, 1)
        info = depth["info"]
        assert info["is_depth_map"] and info["depth_unit"] == "mm" and info["video.pix_fmt"] == "gray12le"
        for key in (f"observation.extrinsics.{cam}", f"sim.camera_extrinsics.{cam}"):
            assert {k: feats[key][k] for k in ("dtype", "shape")} == pose, key
        assert feats[f"observation.intrinsics.{cam}"]["shape"] == (3, 3)
        assert feats[f"sim.segmentation.{cam}"]["shape"] == (64, 64)
        assert (
            feats[f"sim.segmentation.{cam}"]["info"]["labels"]
            == feats["sim.segmentation.front"]["info"]["labels"]
        )
    assert ds.meta.camera_keys == [
        "observation.images.front",
        "observation.images.front_depth",
        "observation.images.wrist",
        "observation.images.wrist_depth",
    ]
    frames = [ds[i] for i in range(6)]  # episode 0
    first = frames[0]
    for cam in CAMS:
        assert first[f"observation.images.{cam}"].shape == (3, 64, 64)
        assert first[f"observation.images.{cam}_depth"].shape == (1, 64, 64)
        for f in frames:  # the policy's pose of each camera is the simulator's
            np.testing.assert_array_equal(
                f[f"observation.extrinsics.{cam}"], f[f"sim.camera_extrinsics.{cam}"]
            )
    front = [f["observation.extrinsics.front"] for f in frames]
    wrist = [f["observation.extrinsics.wrist"].numpy() for f in frames]
    assert all(torch.equal(T, front[0]) for T in front)  # fixed
    assert np.linalg.norm(wrist[-1][:3, 3] - wrist[0][:3, 3]) > 0.02  # on the gripper, which moved
    env = GstvlaFetchEnv("pick_place", observation_height=64, observation_width=64, cameras=CAMS)
    try:
        obs, _ = env.reset(seed=3)
        for cam in CAMS:
            stored, live = metric_depth(first[f"observation.images.{cam}_depth"].numpy()), obs[f"depth.{cam}"]
            assert np.array_equal(stored == 0, live == 0) and (live > 0).mean() > 0.5, cam
            assert np.abs(stored - live).max() < 0.5e-3 + 0.5 * (live.max() + 3.5) * 3.3e-4, cam
            np.testing.assert_array_equal(
                first[f"observation.intrinsics.{cam}"].numpy(), env.camera_intrinsics[cam]
            )
            np.testing.assert_array_equal(
                first[f"observation.extrinsics.{cam}"].numpy(), obs[f"extrinsics.{cam}"]
            )
            np.testing.assert_array_equal(
                first[f"sim.segmentation.{cam}"].numpy(), env.render_segmentation(cam)
            )
    finally:
        env.close()
    # the wrist camera's K: 64 px and fovy 60 deg, f = 32 / tan(30 deg)
    assert abs(first["observation.intrinsics.wrist"][0, 0].item() - 32 / np.tan(np.deg2rad(30))) < 1e-4
    # the settings a resumed run must match name the cameras; one camera leaves them out (as before)
    from lerobot_gstvla.scripts.record import _settings

    assert _settings(cfg)["env"]["cameras"] == ["front", "wrist"]
    assert "cameras" not in _settings(RecordConfig())["env"]


def test_segmentation_ids_are_named_per_instruction(recorded):
    """The annotator reads the object names from the dataset, not from the simulator's task table."""
    _, ds = recorded
    labels = ds.meta.features["sim.segmentation.front"]["info"]["labels"]
    cubes = ["red cube", "green cube", "yellow cube"]
    assert labels == {f"pick up the {c} and place it on the purple target": cubes for c in cubes}
    assert {f["task"] for f in (ds[0], ds[len(ds) - 1])} <= set(labels)


def test_ground_truth_is_consistent_per_frame(recorded):
    _, ds = recorded
    frames = [ds[i] for i in range(ds.meta.episodes["length"][0])]
    phases = [int(f["sim.expert_phase"]) for f in frames]
    assert phases == sorted(phases) and {0, 1, 2, 3} <= set(phases)  # approach, descend, grasp, transport
    last = frames[-1]
    target = int(last["sim.target_object"])
    assert 0 <= target < 3 and last["sim.object_poses"].shape == (3, 7)
    # Kept because it succeeded: the last frame is the one before the step that brought the named cube
    # within 5 cm of the goal, and one step moves the gripper at most 5 cm.
    gap = [np.linalg.norm(f["sim.object_poses"][target, :3] - f["sim.goal"]) for f in frames]
    assert gap[-1] < 0.05 + 0.05 and gap[-1] < gap[0] - 0.05
    # ee_pose and the camera extrinsics reproduce the state vector (gripper in the camera frame).
    T = last["sim.camera_extrinsics.front"].double()
    ee_cam = T[:3, :3].T @ (last["sim.ee_pose"][:3].double() - T[:3, 3])
    np.testing.assert_allclose(ee_cam.numpy(), last["observation.state"][:3].numpy(), atol=1e-5)


def _progress(root):
    path = root / PROGRESS_FILE
    return json.loads(path.read_text()) if path.exists() else None


def _reach_command(root):
    """gstvla-record of 6 reach episodes at 64 px, committed two at a time, into ``root``, and its env."""
    cmd = [
        sys.executable,
        "-m",
        "lerobot_gstvla.scripts.record",
        "--env.type=gstvla_fetch",
        "--env.task=reach",
        "--env.observation_height=64",
        "--env.observation_width=64",
        "--episodes=6",
        "--segmentation=false",
        "--dataset.repo_id=local/reach",
        f"--dataset.root={root}",
        "--dataset.video=false",
        "--commit_every=2",
    ]
    return cmd, dict(os.environ, MUJOCO_GL="egl", HF_HUB_OFFLINE="1")


def _start_and_wait_for_episodes(cmd, env, root, n: int, stderr) -> subprocess.Popen:
    """Start gstvla-record and return once its progress file lists ``n`` kept episodes (or 120 s pass)."""
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=stderr, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        p = _progress(root)
        if p and len(p["episodes"]) >= n:
            break
        time.sleep(0.02)
    return proc


def test_interrupted_run_resumes_without_duplicates(tmp_path):
    root = tmp_path / "reach"
    cmd, env = _reach_command(root)
    proc = _start_and_wait_for_episodes(cmd, env, root, 2, stderr=subprocess.PIPE)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]  # interrupted: finalized, but not done
    kept_first = _progress(root)["episodes"]
    assert 2 <= len(kept_first) < 6, "the run was not interrupted early enough to test resuming"
    rerun = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=180)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    ds = LeRobotDataset("local/reach", root=root, depth_output_unit="m")
    seeds = [int(ds[i]["sim.seed"]) for i in range(len(ds))]
    episodes = [int(ds[i]["episode_index"]) for i in range(len(ds))]
    assert ds.meta.total_episodes == 6
    assert sorted(set(seeds)) == [0, 1, 2, 3, 4, 5]
    assert all(seeds[k] == episodes[k] for k in range(len(ds)))  # episode k is seed k, each exactly once


def _record_tasks(root, task: str, size: int, episodes: int, **kw) -> LeRobotDataset:
    """A multi-task recording without masks or video at size x size pixels, reloaded."""
    cfg = RecordConfig(
        env=GstvlaFetchEnvConfig(task=task, observation_height=size, observation_width=size),
        dataset=RecordDatasetConfig(repo_id=f"local/{root.name}", root=str(root), video=False),
        episodes=episodes,
        segmentation=False,
        **kw,
    )
    record(cfg)
    return LeRobotDataset(f"local/{root.name}", root=root, depth_output_unit="m")


def test_several_tasks_cycle_in_one_dataset_with_padded_objects(tmp_path):
    ds = _record_tasks(tmp_path / "multi", "reach,pick_color", 64, 2)
    assert ds.meta.total_episodes == 2
    first = ds[0]
    last = ds[len(ds) - 1]
    assert first["task"] == "move the gripper to the purple target"  # episode 0: reach, no cube
    assert last["task"].startswith("pick up the ") and last["task"].endswith(
        "cube and place it on the purple target"
    )
    assert first["sim.object_valid"].tolist() == [False, False, False]
    assert last["sim.object_valid"].tolist() == [True, True, True]
    assert first["sim.object_poses"].abs().sum() == 0 and last["sim.object_poses"].abs().sum() > 0


def test_task_weights_repeat_a_task_within_each_cycle(tmp_path):
    from lerobot_gstvla.scripts.record import task_cycle

    assert task_cycle(["reach", "push", "pick_place"], {"reach": 3}) == [0, 0, 0, 1, 2]
    assert task_cycle(["reach", "push"], {}) == [0, 1]
    root = tmp_path / "weighted"
    ds = _record_tasks(root, "reach,push", 32, 4, task_weights={"reach": 2})
    first_task = {}
    for i in range(len(ds)):
        first_task.setdefault(int(ds[i]["episode_index"]), ds[i]["task"])
    reach, push = "move the gripper to the purple target", "push the red cube to the purple target"
    assert [first_task[e] for e in range(4)] == [reach, reach, push, reach]  # cycle reach, reach, push
    progress = json.loads((root / PROGRESS_FILE).read_text())
    assert progress["settings"]["task_weights"] == {"reach": 2}


@pytest.mark.parametrize(
    ("weights", "message"), [({"pick_color": 2}, "does not list"), ({"reach": 0}, "whole number >= 1")]
)
def test_task_weights_must_name_listed_tasks_with_whole_weights(weights, message):
    with pytest.raises(ValueError, match=message):
        RecordConfig(env=GstvlaFetchEnvConfig(task="reach,push"), task_weights=weights)


def _episodes(task: str, seed: int, n_objects: int, variants: list[dict]) -> list[tuple[list, bool]]:
    """run_episode of one seed once per keyword variant (32 px, no masks)."""
    from lerobot_gstvla.scripts.interrupt import StopRequest
    from lerobot_gstvla.scripts.record import run_episode

    env = GstvlaFetchEnv(task, observation_height=32, observation_width=32)
    try:
        with StopRequest() as stop:
            return [run_episode(env, task, seed, False, stop, n_objects, **kw) for kw in variants]
    finally:
        env.close()


def test_hold_steps_record_the_expert_holding_after_success():
    (plain, ok), (held, ok_held) = _episodes("reach", 3, 0, [{}, {"hold_steps": 4}])
    assert ok and ok_held and len(held) == len(plain) + 4
    for a, b in zip(plain, held, strict=False):  # the same episode up to the success step
        np.testing.assert_array_equal(a["action"], b["action"])
    goal = held[-1]["sim.goal"]
    for frame in held[len(plain) :]:  # at the goal (within the 5 cm success radius), moving less and less
        assert np.linalg.norm(frame["sim.ee_pose"][:3] - goal) < 0.05
    moves = [np.abs(f["action"][:3]).max() for f in held[len(plain) :]]
    assert moves[-1] < moves[0] and moves[-1] < 0.2


def test_action_noise_executes_a_perturbed_action_and_records_the_experts():
    from lerobot_gstvla.envs.experts import STEP_M

    (clean, _), (noisy, _), (again, _) = _episodes(
        "pick_place", 11, 1, [{}, {"action_noise": 0.3}, {"action_noise": 0.3}]
    )
    assert [f["action"].tolist() for f in noisy] == [
        f["action"].tolist() for f in again
    ]  # seeded by the episode
    # the second frame's state differs from the clean run's by the noise of the first step (5 cm per unit)
    shift = np.linalg.norm(noisy[1]["sim.ee_pose"][:3] - clean[1]["sim.ee_pose"][:3])
    assert 0.002 < shift < 0.05
    # each recorded action is the expert's answer to the state the frame shows: in the approach phase,
    # 0.8 of the gap to 8 cm above the cube per 5 cm action unit, clipped (hand formula of PickPlaceExpert)
    approach = [f for f in noisy if f["sim.expert_phase"][0] == 0]
    assert len(approach) >= 2
    for f in approach:
        ee, cube = f["sim.ee_pose"][:3], f["sim.object_poses"][0, :3]
        expected = np.clip(0.8 * (cube + [0, 0, 0.08] - ee) / STEP_M, -1, 1)
        np.testing.assert_allclose(f["action"][:3], expected, atol=1e-5)
        assert f["action"][3] == 1.0  # fingers open, never noised


def test_a_killed_run_keeps_every_saved_episode_loadable_and_resumes(tmp_path):
    root = tmp_path / "reach"
    cmd, env = _reach_command(root)
    proc = _start_and_wait_for_episodes(cmd, env, root, 2, stderr=subprocess.DEVNULL)
    proc.kill()  # SIGKILL: no handler, no finalize
    proc.wait(timeout=60)
    kept = _progress(root)["episodes"]
    assert 2 <= len(kept) < 6, "the run was not killed early enough"
    ds = LeRobotDataset("local/reach", root=root, depth_output_unit="m")  # loadable as it is
    assert ds.meta.total_episodes in (len(kept), len(kept) + 2)  # + the batch committed as the kill came
    assert (
        len(ds) == ds.meta.total_frames
        and int(ds[len(ds) - 1]["episode_index"]) == ds.meta.total_episodes - 1
    )
    rerun = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=180)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    ds = LeRobotDataset("local/reach", root=root, depth_output_unit="m")
    assert ds.meta.total_episodes == 6
    assert sorted({int(ds[i]["sim.seed"]) for i in range(len(ds))}) == [0, 1, 2, 3, 4, 5]


def test_episodes_in_memory_at_a_kill_are_recorded_again_in_seed_order(tmp_path):
    root = tmp_path / "reach"
    _record_tasks(root, "reach", 64, 2, commit_every=2)
    progress = _progress(root)
    assert progress["episodes"] == [0, 1] and progress["pending"] == []
    # as a kill leaves it: seed 2 succeeded but was still in memory, seed 3 was tried after it
    progress["pending"], progress["tried_seeds"] = [2], [0, 1, 2, 3]
    (root / PROGRESS_FILE).write_text(json.dumps(progress))
    ds = _record_tasks(root, "reach", 64, 3, commit_every=2)
    assert sorted({int(ds[i]["sim.seed"]) for i in range(len(ds))}) == [0, 1, 2]  # not seed 4
    assert _progress(root)["episodes"] == [0, 1, 2] and _progress(root)["tried_seeds"] == [0, 1, 2]


def test_writer_commits_in_batches_and_tells_what_a_kill_lost(tmp_path):
    from lerobot_gstvla.data.writer import EpisodeWriter

    feats = {"x": {"dtype": "float32", "shape": (1,), "names": None}}
    root = tmp_path / "w"

    def create(path):
        return LeRobotDataset.create("local/w", 10, feats, root=path, use_videos=False)

    def reopen():
        return EpisodeWriter.open(root, "local/w", "meta/p.json", {"a": 1}, create, "test", commit_every=2)

    def episode(k):  # two frames whose value is the episode's entry
        return [{"x": np.array([float(k)], np.float32), "task": "t"} for _ in range(2)]

    writer = reopen()
    for k in range(3):
        writer.write_episode(episode(k), k)
    assert writer.episodes == [0, 1] and writer.entries == [0, 1, 2]
    # no close(): as after a kill, episode 2 exists only in memory
    writer = reopen()
    assert writer.episodes == [0, 1] and writer.lost == [2] and writer.entries == [0, 1]
    for k in (2, 3):
        writer.write_episode(episode(k), k)  # the second one commits the batch
    progress = json.loads((root / "meta/p.json").read_text())
    # as a kill between the commit and the progress file leaves it: the batch is on disk, still pending
    progress["episodes"], progress["pending"] = [0, 1], [2, 3]
    (root / "meta/p.json").write_text(json.dumps(progress))
    writer = reopen()
    assert writer.episodes == [0, 1, 2, 3] and writer.lost == []
    writer.write_episode(episode(4), 4)
    writer.close()  # commits the last, odd episode
    ds = LeRobotDataset("local/w", root=root)
    assert ds.meta.total_episodes == 5
    values = np.asarray(ds.hf_dataset.with_format("numpy")["x"]).ravel().tolist()
    assert values == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4]
    with pytest.raises(ValueError, match="commit at least every episode"):
        EpisodeWriter(None, root / "meta/p.json", {}, {}, commit_every=0)


def test_a_positions_only_recording_has_the_4d_state_and_resumes_only_with_it(tmp_path):
    from lerobot_gstvla.data.poses import camera_from_world

    root = tmp_path / "still"

    def cfg(**env_kw):
        return RecordConfig(
            env=GstvlaFetchEnvConfig(task="reach", observation_height=32, observation_width=32, **env_kw),
            dataset=RecordDatasetConfig(repo_id="local/still", root=str(root), video=False),
            episodes=1,
            segmentation=False,
        )

    record(cfg(state_velocity=False))
    ds = LeRobotDataset("local/still", root=root, depth_output_unit="m")
    assert ds.meta.features["observation.state"]["names"] == ["ee_x", "ee_y", "ee_z", "gripper_width"]
    for i in range(len(ds)):  # the gripper in the camera frame, then the finger opening (shut in reach)
        f = ds[i]
        T = f["sim.camera_extrinsics.front"].numpy().astype(np.float64)
        expected = camera_from_world(f["sim.ee_pose"].numpy()[:3].astype(np.float64), T)
        np.testing.assert_allclose(f["observation.state"][:3].numpy(), expected, atol=1e-5)
        assert f["observation.state"].shape == (4,) and 0 <= float(f["observation.state"][3]) < 0.01
    assert json.loads((root / PROGRESS_FILE).read_text())["settings"]["env"]["state_velocity"] is False
    with pytest.raises(ValueError, match="pass the same settings to resume"):
        record(cfg())  # the default 8-D state would mix two layouts in one dataset
    # the default is left out of the settings, so datasets recorded before the flag existed still resume
    from lerobot_gstvla.scripts.record import _settings

    assert "state_velocity" not in _settings(cfg())["env"] and "task" in _settings(cfg())["env"]
