"""gstvla-annotate on recorded Fetch demonstrations: DA-CoT targets against the simulator's truth, depth and K
added to a dataset without them, interruption safety, in-place with a backup, and a real lerobot-train run."""

import hashlib
import math
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")

from lerobot.datasets.dataset_tools import remove_feature  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402
from tiny_models import TINY_DEPTH  # noqa: E402

import lerobot_gstvla.scripts.annotate as script  # noqa: E402
from lerobot_gstvla.dacot.schema import SLICES, WAYPOINTS  # noqa: E402
from lerobot_gstvla.data.annotation.episodes import DepthConfig, IntrinsicsConfig  # noqa: E402
from lerobot_gstvla.data.poses import camera_from_world, quat_to_mat  # noqa: E402
from lerobot_gstvla.envs.configs import GstvlaFetchEnvConfig  # noqa: E402
from lerobot_gstvla.envs.tasks import TABLE_TOP_Z  # noqa: E402
from lerobot_gstvla.model.geometry import intrinsics_from_fovy  # noqa: E402
from lerobot_gstvla.scripts.annotate import AnnotateConfig  # noqa: E402
from lerobot_gstvla.scripts.cli_args import LocalDatasetArg  # noqa: E402
from lerobot_gstvla.scripts.record import RecordConfig, RecordDatasetConfig, record  # noqa: E402

SIZE = 128
# lerobot-train steps of the stage-2 run: enough for the CoT loss of the random tiny LM to fall.
STAGE2_STEPS = 10


def _cfg(root, out, **kw) -> AnnotateConfig:
    return AnnotateConfig(
        dataset=LocalDatasetArg(repo_id="local/pp", root=str(root)), output_root=str(out), **kw
    )


def _digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode() + p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "pick_place"
    record(
        RecordConfig(
            env=GstvlaFetchEnvConfig(task="pick_place", observation_height=SIZE, observation_width=SIZE),
            dataset=RecordDatasetConfig(repo_id="local/pp", root=str(root), video=False),
            episodes=3,
        )
    )
    return root


@pytest.fixture(scope="module")
def annotated(recorded, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "pick_place_dacot"
    script.annotate(_cfg(recorded, out))
    ds = LeRobotDataset("local/pp", root=out, depth_output_unit="m")
    return out, ds.hf_dataset.with_format("numpy")


def _truth(hf):
    """Per episode: frame indices, camera-frame truth (cube centre, ee), and the expert's phases."""
    col = {
        k: np.stack(hf[k]).astype(np.float64)
        for k in (
            "sim.ee_pose",
            "sim.camera_extrinsics.front",
            "sim.object_poses",
            "sim.object_half_extents",
            "observation.dacot",
            "sim.goal",
        )
    }
    col["valid"] = np.stack(hf["observation.dacot_valid"])
    col["phase"] = np.stack(hf["sim.expert_phase"]).reshape(-1)
    episodes = np.stack(hf["episode_index"]).reshape(-1)
    for ep in np.unique(episodes):
        idx = np.flatnonzero(episodes == ep)
        T = col["sim.camera_extrinsics.front"][idx[0]]
        yield idx, T, col


def _ray_box(p0, p1, centre, R, half):
    """Entry point of the ray p0 -> p1 into the box (world)."""
    d = (p1 - p0) / np.linalg.norm(p1 - p0)
    o, dl = R.T @ (p0 - centre), R.T @ d
    t0, t1 = (-half - o) / dl, (half - o) / dl
    return p0 + np.minimum(t0, t1).max() * d


def test_waypoints_fall_where_the_expert_changes_phase(annotated):
    _, hf = annotated
    for idx, T, col in _truth(hf):
        phase, ee = col["phase"][idx], camera_from_world(col["sim.ee_pose"][idx, :3], T)
        want = {
            "pre_grasp": int(np.argmax(phase >= 1)),  # approach -> descend
            "grasp": int(np.argmax(phase >= 3)),  # grasp (fingers closing) -> transport
            "retract": int(np.argmax(phase >= 4)) if (phase >= 4).any() else len(idx) - 1,
        }
        vec, ok = col["observation.dacot"][idx], col["valid"][idx]
        for name in WAYPOINTS:
            assert ok[:, SLICES[name]].all()
            target = ee + vec[:, SLICES[name]][:, :3]  # every frame points at the same waypoint
            np.testing.assert_allclose(target, np.broadcast_to(ee[want[name]], target.shape), atol=1e-5)
        # Rotation part: axis-angle of R_w R_t^T in the camera frame, checked on frame 0 -> grasp.
        R = T[:3, :3].T @ np.stack([quat_to_mat(q) for q in col["sim.ee_pose"][idx, 3:]])
        dr = vec[0, SLICES["grasp"]][3:]
        angle = np.linalg.norm(dr)
        cos = (np.trace(R[want["grasp"]] @ R[0].T) - 1) / 2
        assert abs(np.cos(angle) - cos) < 1e-5


def test_centroid_from_masks_within_1cm_of_the_simulator(annotated):
    _, hf = annotated
    box_err, surface_err = [], []
    for idx, T, col in _truth(hf):
        for i in idx[col["valid"][idx, 0]]:
            true = camera_from_world(col["sim.object_poses"][i, 0, :3], T)
            box_err.append(np.linalg.norm(col["observation.dacot"][i, SLICES["centroid"]] - true))
    assert len(box_err) >= 15  # the unoccluded frames before the gripper reaches the cube
    assert np.median(box_err) < 0.01
    # The raw visible-surface centroid lies in front of the centre: the box fit is what brings it under 1 cm.
    from lerobot_gstvla.data.annotation.locators import backproject_depth

    ds = LeRobotDataset("local/pp", root=annotated[0], depth_output_unit="m")
    for i in (0, 20, 40):
        f = ds[i]
        points, ok = backproject_depth(
            f["observation.images.front_depth"][0].double().numpy(),
            f["observation.intrinsics.front"].double().numpy(),
        )
        mask = (f["sim.segmentation.front"].numpy() == 1) & ok
        true = camera_from_world(
            f["sim.object_poses"][0, :3].double().numpy(), f["sim.camera_extrinsics.front"].double().numpy()
        )
        surface_err.append(np.linalg.norm(points[mask].mean(0) - true))
    assert min(surface_err) > 0.012 > np.median(box_err)


def test_contact_and_relations_match_the_simulator(annotated):
    _, hf = annotated
    contact_err, table_err = [], []
    for idx, T, col in _truth(hf):
        vec, ok = col["observation.dacot"][idx], col["valid"][idx]
        ee_w = col["sim.ee_pose"][idx, :3]
        phase = col["phase"][idx]
        pre, grasp = int(np.argmax(phase >= 1)), int(np.argmax(phase >= 3))
        cube = col["sim.object_poses"][idx[grasp], 0]
        half = col["sim.object_half_extents"][idx[0], 0]
        contact_w = _ray_box(ee_w[pre], ee_w[grasp], cube[:3], quat_to_mat(cube[3:]), half)
        down = T[:3, :3].T @ np.array([0.0, 0.0, -1.0])
        for t in np.flatnonzero(ok[:, SLICES["contact_offset"]].all(1) & (np.arange(len(idx)) <= grasp)):
            pred = vec[t, SLICES["centroid"]] + vec[t, SLICES["contact_offset"]]
            contact_err.append(np.linalg.norm(pred - camera_from_world(contact_w, T)))
            assert vec[t, SLICES["approach_normal"]] @ down > np.cos(np.deg2rad(5))  # a grasp from above
        for t in np.flatnonzero(ok[:, SLICES["object_to_table"]].all(1)):
            centre = col["sim.object_poses"][idx[t], 0, :3]
            bottom = centre - [0, 0, col["sim.object_half_extents"][idx[t], 0, 2]]
            true = T[:3, :3].T @ (np.array([*bottom[:2], TABLE_TOP_Z]) - bottom)
            table_err.append(np.linalg.norm(vec[t, SLICES["object_to_table"]] - true))
            goal = camera_from_world(col["sim.goal"][idx[t]], T) - camera_from_world(centre, T)
            assert np.linalg.norm(vec[t, SLICES["object_to_target"]] - goal) < 0.015
    assert len(contact_err) >= 15 and np.median(contact_err) < 0.01
    assert np.median(table_err) < 0.01


def test_dataset_without_depth_k_or_masks_gets_depth_k_and_no_fabricated_thoughts(recorded, tmp_path, caplog):
    import torch
    from transformers import AutoModelForDepthEstimation, DepthAnythingConfig

    torch.manual_seed(0)
    AutoModelForDepthEstimation.from_config(DepthAnythingConfig(**TINY_DEPTH)).save_pretrained(
        tmp_path / "depth"
    )
    bare = tmp_path / "bare"
    remove_feature(
        LeRobotDataset("local/pp", root=recorded),
        ["observation.images.front_depth", "observation.intrinsics.front", "sim.segmentation.front"],
        output_dir=bare,
        repo_id="local/pp",
    )
    with pytest.raises(ValueError, match="--depth.name"):
        script.annotate(_cfg(bare, tmp_path / "never"))
    with pytest.raises(ValueError, match="--intrinsics.fovy"):
        script.annotate(_cfg(bare, tmp_path / "never", depth=DepthConfig(name=str(tmp_path / "depth"))))
    out = tmp_path / "out"
    script.annotate(
        _cfg(
            bare,
            out,
            depth=DepthConfig(name=str(tmp_path / "depth"), input_size=56),
            intrinsics=IntrinsicsConfig(fovy=43.3),
        )
    )
    assert "c1, c2 and c3 are marked invalid on every frame" in caplog.text
    ds = LeRobotDataset("local/pp", root=out, depth_output_unit="m")
    assert (
        ds.meta.depth_keys == ["observation.images.front_depth"]
        and ds.meta.info["features"]["observation.images.front_depth"]["info"]["depth_unit"] == "m"
    )
    f = ds[5]
    assert f["observation.images.front_depth"].shape == (1, SIZE, SIZE)
    assert (f["observation.images.front_depth"] > 0).all() and (
        f["observation.images.front_depth"] <= 20
    ).all()  # sigmoid * 20 m
    np.testing.assert_allclose(
        f["observation.intrinsics.front"].numpy(), intrinsics_from_fovy(43.3, SIZE, SIZE)
    )
    valid = np.stack(ds.hf_dataset.with_format("numpy")["observation.dacot_valid"])
    assert not valid[:, :15].any()  # c1, c2, c3: nothing without masks or a detector
    assert valid[:, 15:].all()  # c4 from the end-effector trajectory


def test_interrupted_run_leaves_the_input_intact_and_resumes(recorded, annotated, tmp_path, monkeypatch):
    before = _digest(recorded)
    out = tmp_path / "out"
    real, calls = script.annotate_episode, []

    def interrupt_during_second(ep, cfg):
        calls.append(1)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGINT)  # as Ctrl-C: handled between episodes
        return real(ep, cfg)

    monkeypatch.setattr(script, "annotate_episode", interrupt_during_second)
    with pytest.raises(SystemExit) as stop:
        script.annotate(_cfg(recorded, out))
    assert stop.value.code == 130
    assert not out.exists() and (tmp_path / ".out.partial").exists()
    assert _digest(recorded) == before

    def fail_on_third(ep, cfg):  # a crash mid-run is no worse than a signal
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("crash")
        return real(ep, cfg)

    monkeypatch.setattr(script, "annotate_episode", fail_on_third)
    with pytest.raises(RuntimeError, match="crash"):
        script.annotate(_cfg(recorded, out))
    assert not out.exists() and _digest(recorded) == before

    def count(ep, cfg):
        calls.append(1)
        return real(ep, cfg)

    monkeypatch.setattr(script, "annotate_episode", count)
    calls.clear()
    script.annotate(_cfg(recorded, out))
    assert len(calls) == 1  # resumed: only the third episode was left
    hf = LeRobotDataset("local/pp", root=out).hf_dataset.with_format("numpy")
    full = annotated[1]
    assert len(hf) == len(full) and not (tmp_path / ".out.partial").exists()
    np.testing.assert_array_equal(np.stack(hf["observation.dacot"]), np.stack(full["observation.dacot"]))
    np.testing.assert_array_equal(np.stack(hf["episode_index"]), np.stack(full["episode_index"]))
    with pytest.raises(FileExistsError, match="exists"):
        script.annotate(_cfg(recorded, out))


def test_killed_run_leaves_the_input_intact_and_a_rerun_completes(recorded, annotated, tmp_path):
    import json
    import time

    before, out = _digest(recorded), tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "lerobot_gstvla.scripts.annotate",
        "--dataset.repo_id=local/pp",
        f"--dataset.root={recorded}",
        f"--output_root={out}",
        "--commit_every=1",  # every episode durable as it is written: the kill comes after the first
    ]
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    progress = tmp_path / ".out.partial" / script.PROGRESS_FILE
    deadline = time.time() + 120
    while proc.poll() is None and time.time() < deadline:
        if progress.exists() and len(json.loads(progress.read_text())["episodes"]) >= 1:
            break
        time.sleep(0.01)
    proc.kill()  # SIGKILL: no handler runs, the partial build is left unfinalized
    proc.wait(timeout=60)
    assert len(json.loads(progress.read_text())["episodes"]) < 3, "the run finished before it could be killed"
    assert not out.exists() and _digest(recorded) == before
    killed_at = len(json.loads(progress.read_text())["episodes"])
    partial = LeRobotDataset("local/pp", root=tmp_path / ".out.partial")  # every saved episode is on disk
    assert partial.meta.total_episodes >= killed_at >= 1
    rerun = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=180)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    assert "starting over" not in rerun.stderr  # resumed after the saved episodes, as after SIGINT
    hf = LeRobotDataset("local/pp", root=out).hf_dataset.with_format("numpy")
    np.testing.assert_array_equal(
        np.stack(hf["observation.dacot"]), np.stack(annotated[1]["observation.dacot"])
    )
    assert _digest(recorded) == before


def test_in_place_keeps_a_backup(recorded, tmp_path):
    root = tmp_path / "pp"
    shutil.copytree(recorded, root)
    before = _digest(root)
    script.annotate(
        AnnotateConfig(dataset=LocalDatasetArg(repo_id="local/pp", root=str(root)), in_place=True)
    )
    assert _digest(tmp_path / "pp.bak") == before
    assert "observation.dacot" in LeRobotDataset("local/pp", root=root).meta.features


def test_lerobot_train_stage2_consumes_the_annotation(annotated, tmp_path):
    out, _ = annotated
    cmd = [
        str(Path(sys.executable).with_name("lerobot-train")),
        "--config_path=policies_config/tiny_stage1.json",
        "--policy.stage=2",
        "--dataset.repo_id=local/pp",
        f"--dataset.root={out}",
        "--dataset.depth_output_unit=m",
        "--policy.push_to_hub=false",
        "--num_workers=0",
        f"--output_dir={tmp_path / 'train'}",
        f"--steps={STAGE2_STEPS}",
        "--policy.scheduler_warmup_steps=2",  # the learning rate is up after 2 of the steps
        "--batch_size=2",
        "--log_freq=1",
        "--save_checkpoint=false",
    ]
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1")
    run = subprocess.run(
        cmd, env=env, capture_output=True, text=True, timeout=300, cwd=Path(__file__).resolve().parents[1]
    )
    assert run.returncode == 0, run.stderr[-3000:]
    logs = run.stdout + run.stderr
    # Pins that stage 2 learns from the annotation: every logged step has a positive CoT loss (the
    # DA-CoT targets reached the LM) and the loss falls over the run (mean of the last logged steps
    # below the mean of the first ones; one step per log line, log_freq=1).
    cot = [float(v) for v in re.findall(r"cot_loss:([0-9.eE+-]+)", logs)]
    assert f"step:{STAGE2_STEPS}" in logs and len(cot) == STAGE2_STEPS, logs[-3000:]
    assert all(math.isfinite(v) and v > 0 for v in cot), cot
    assert sum(cot[-3:]) / 3 < sum(cot[:3]) / 3, cot


def test_rotation_vector_is_the_axis_angle_of_the_matrix():
    from lerobot_gstvla.data.annotation.annotator import rotation_vector

    rng = np.random.default_rng(0)
    for angle in (0.0, 0.3, 2.0, np.pi - 1e-6, np.pi):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        R = np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx  # Rodrigues
        rv = rotation_vector(R)
        assert abs(np.linalg.norm(rv) - angle) < 1e-5
        if angle > 0:
            assert abs(abs(rv @ axis) - angle) < 1e-4  # same axis (sign free at pi)


def test_stops_below_half_a_centimetre_per_second_are_phase_boundaries():
    from lerobot_gstvla.data.annotation.annotator import (
        AnnotatorConfig,
        find_waypoints,
        phase_boundaries,
        speeds,
    )

    # 10 Hz: move 5 mm/step, halt 3 frames (0.2 cm/s drift), move, halt 4 frames (0.1 cm/s), move; no gripper signal.
    steps = [0.005] * 5 + [0.0002] * 3 + [0.005] * 4 + [0.0001] * 4 + [0.005] * 3
    pos = np.column_stack([np.cumsum([0.0, *steps]), np.zeros(len(steps) + 1), np.ones(len(steps) + 1)])
    speed = speeds(pos, fps=10)
    cfg = AnnotatorConfig()
    assert phase_boundaries(speed, cfg) == [6, 13]  # the first frame of each stop
    # Without gripper events the grasp is the slowest boundary; the pre-grasp the one before it.
    assert find_waypoints(pos, None, 10, cfg) == {"pre_grasp": 6, "grasp": 13, "retract": 19}
    assert phase_boundaries(speed, AnnotatorConfig(stop_speed=0.0015, dip_ratio=0.0)) == [
        13
    ]  # 0.2 cm/s is motion


def test_detector_boxes_on_the_depth_map_give_the_centroid_within_1cm(annotated):
    """The detector back-end's geometry with a perfect detector: the segmentation's bounding box, 2 px loose."""
    from lerobot_gstvla.data.annotation.annotator import AnnotatorConfig, Episode, annotate_episode
    from lerobot_gstvla.data.annotation.locators import backproject_depth, box_to_mask

    ds = LeRobotDataset("local/pp", root=annotated[0], depth_output_unit="m")
    n = int(ds.meta.episodes["length"][0])
    frames = [ds[i] for i in range(n)]
    depth = np.stack([f["observation.images.front_depth"][0].double().numpy() for f in frames])
    K = np.stack([f["observation.intrinsics.front"].double().numpy() for f in frames])
    masks = []
    for t, f in enumerate(frames):
        rows, cols = np.nonzero(f["sim.segmentation.front"].numpy() == 1)
        points, ok = backproject_depth(depth[t], K[t])
        box = (cols.min() - 2.0, rows.min() - 2.0, cols.max() + 3.0, rows.max() + 3.0)
        masks.append(box_to_mask(box, points, ok, ring_width=6, min_height_m=0.01))
    result = annotate_episode(Episode(depth, K, masks, fps=25.0), AnnotatorConfig())
    T = frames[0]["sim.camera_extrinsics.front"].double().numpy()
    err = [
        np.linalg.norm(
            result.vector[t, :3] - camera_from_world(f["sim.object_poses"][0, :3].double().numpy(), T)
        )
        for t, f in enumerate(frames)
        if result.valid[t, 0]
    ]
    assert len(err) >= 5 and np.median(err) < 0.01


def test_a_gripper_closing_during_a_halt_marks_the_halt_as_the_grasp():
    from lerobot_gstvla.data.annotation.annotator import AnnotatorConfig, find_waypoints

    # 10 Hz: approach, slow to a hover, descend, halt 5 frames (closing from the 3rd), lift, halt, carry.
    steps = [0.01] * 4 + [0.0003] * 2 + [0.01] * 3 + [0.0001] * 5 + [0.01] * 3 + [0.0001] * 2 + [0.01] * 2
    pos = np.column_stack([np.cumsum([0.0, *steps]), np.zeros(len(steps) + 1), np.zeros(len(steps) + 1)])
    gripper = np.ones(len(pos))
    gripper[12:] = 0.4  # closes at frame 12, inside the halt that starts at frame 10
    cfg = AnnotatorConfig()
    assert find_waypoints(pos, gripper, 10, cfg) == {"pre_grasp": 5, "grasp": 10, "retract": 18}


def _cube(centre, half=0.025):
    """A measured box of a cube resting on the plane z = 0 (normal +z, camera above)."""
    from lerobot_gstvla.data.annotation.annotator import ObjectBox

    c = np.asarray(centre, float)
    axes = np.array(
        [[0.0, 0, 1], [1, 0, 0], [0, 1, 0]]
    )  # rows: the support normal, then two axes on the plane
    return ObjectBox(c.copy(), axes, axes @ c - half, axes @ c + half)


def _hidden_episode(ee, gripper=None, rot=None):
    from lerobot_gstvla.data.annotation.annotator import Episode

    T = len(ee)
    return Episode(
        np.zeros((T, 2, 2)),
        np.tile(np.eye(3), (T, 1, 1)),
        [None] * T,
        10.0,
        np.asarray(ee, float),
        rot,
        None if gripper is None else np.asarray(gripper, float),
    )


def test_a_hidden_held_object_moves_rigidly_with_the_gripper():
    from lerobot_gstvla.data.annotation.annotator import AnnotatorConfig, carry_hidden
    from lerobot_gstvla.data.annotation.locators import Plane

    # seen at frames 0-1, grasped at frame 1 (gripper tip 1 cm from the centre), then hidden while the
    # gripper rises 10 cm and turns 90 degrees about z
    ee = [[0.0, 0.0, 0.035], [0.0, 0.01, 0.025], [0.0, 0.01, 0.125]]
    turn = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    rot = np.stack([np.eye(3), np.eye(3), turn])
    ep = _hidden_episode(ee, gripper=[0.1, 0.05, 0.05], rot=rot)
    boxes = [_cube([0, 0, 0.025]), _cube([0, 0, 0.025]), None]
    centres, bottoms = carry_hidden(boxes, ep, 1, Plane(np.array([0.0, 0, 1]), 0.0), AnnotatorConfig())
    # c = e_2 + R (c_1 - e_1) = (0, .01, .125) + R (0, -.01, 0) = (0.01, 0.01, 0.125)
    np.testing.assert_allclose(centres[2], [0.01, 0.01, 0.125], atol=1e-12)
    np.testing.assert_allclose(bottoms[2], [0.01, 0.01, 0.1], atol=1e-12)


def test_a_hidden_object_slides_with_a_closed_pushing_gripper_and_rests_otherwise():
    from lerobot_gstvla.data.annotation.annotator import AnnotatorConfig, carry_hidden
    from lerobot_gstvla.data.annotation.locators import Plane

    plane, cfg = Plane(np.array([0.0, 0, 1]), 0.0), AnnotatorConfig()  # touching within 2.5 + 2 cm
    boxes = [_cube([0, 0, 0.025])] + [None] * 3
    # closed gripper at cube height, 4 cm behind it, pushing +x by 1 cm a frame: the cube slides 1 cm a frame
    push = _hidden_episode(
        [[-0.05, 0, 0.025], [-0.04, 0, 0.025], [-0.03, 0, 0.025], [-0.02, 0, 0.025]], gripper=[0] * 4
    )
    centres, _ = carry_hidden(boxes, push, None, plane, cfg)
    np.testing.assert_allclose(centres[:, 0], [0.0, 0.01, 0.02, 0.03], atol=1e-12)
    # the same motion 8 cm above the cube (no height overlap), or with an open gripper straddling it: it rests
    above = _hidden_episode([[x, 0, 0.105] for x in (-0.05, -0.04, -0.03, -0.02)], gripper=[0] * 4)
    straddle = _hidden_episode(
        [[-0.05, 0, 0.025], [-0.04, 0, 0.025], [-0.03, 0, 0.025], [-0.02, 0, 0.025]], gripper=[0.1] * 4
    )
    for ep in (above, straddle):
        centres, _ = carry_hidden(boxes, ep, None, plane, cfg)
        np.testing.assert_allclose(centres, np.tile([0, 0, 0.025], (4, 1)), atol=1e-12)
    # moving away from it does not pull it along
    away = _hidden_episode(
        [[-0.03, 0, 0.025], [-0.04, 0, 0.025], [-0.05, 0, 0.025], [-0.06, 0, 0.025]], gripper=[0] * 4
    )
    np.testing.assert_allclose(carry_hidden(boxes, away, None, plane, cfg)[0][:, 0], 0.0, atol=1e-12)


def test_centroid_through_the_grasp_covers_most_frames_within_1cm_of_the_simulator(annotated):
    """Hidden frames (the gripper in front of the cube, then holding it) get the carried estimate: c1 is
    valid on at least 80 % of the frames and stays within 1 cm of the simulator's cube centre."""
    _, hf = annotated
    errors, covered = [], []
    for idx, T, col in _truth(hf):
        for i in idx:
            covered.append(bool(col["valid"][i, SLICES["centroid"]].all()))
            if covered[-1]:
                true = camera_from_world(col["sim.object_poses"][i, 0, :3], T)
                errors.append(np.linalg.norm(col["observation.dacot"][i, SLICES["centroid"]] - true))
    assert np.mean(covered) >= 0.8, np.mean(covered)
    assert np.median(errors) < 0.01 and np.percentile(errors, 90) < 0.02


def test_bad_inputs_are_refused_before_anything_is_created(recorded, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(
        FileNotFoundError, match=r"--dataset.root=.*missing does not exist.*does not download"
    ):
        script.annotate(_cfg(tmp_path / "missing", out))
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="is not a LeRobot dataset"):
        script.annotate(_cfg(tmp_path / "empty", out))
    wrong = AnnotateConfig(
        dataset=LocalDatasetArg(repo_id="local/other", root=str(recorded)), output_root=str(out)
    )
    with pytest.raises(ValueError, match="--dataset.repo_id=local/other but .* was recorded as local/pp"):
        script.annotate(wrong)
    assert not out.exists() and not (tmp_path / ".out.partial").exists()


def test_in_frame_moves_the_centroid_as_a_point_and_every_other_field_as_a_vector():
    """By hand: a quarter turn about z, (x, y, z) -> (-y, x, z), and a shift (1, 2, 3)."""
    from lerobot_gstvla.dacot.schema import DACOT_DIM, in_frame
    from lerobot_gstvla.data.annotation.annotator import rotation_vector

    Q = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Q, [1.0, 2, 3]
    v = np.arange(DACOT_DIM, dtype=np.float64)[None] / 10  # 0.0, 0.1, ... 3.2
    out = in_frame(v, T)[0]
    np.testing.assert_allclose(out[SLICES["centroid"]], [-0.1 + 1, 0.0 + 2, 0.2 + 3])
    np.testing.assert_allclose(out[SLICES["contact_offset"]], [-0.4, 0.3, 0.5])
    np.testing.assert_allclose(out[SLICES["object_to_table"]], [-1.3, 1.2, 1.4])
    np.testing.assert_allclose(out[SLICES["retract"]], [-2.8, 2.7, 2.9, -3.1, 3.0, 3.2])
    # a waypoint's rotation vector turns with the frame: rotvec(Q R_w R_t^T Q^T) = Q rotvec(R_w R_t^T)
    rng = np.random.default_rng(0)
    R_t, R_w = (np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(2))
    R_t, R_w = (R * np.linalg.det(R) for R in (R_t, R_w))  # proper rotations
    delta = np.zeros((1, DACOT_DIM))
    delta[0, SLICES["grasp"].start + 3 : SLICES["grasp"].stop] = rotation_vector(R_w @ R_t.T)
    np.testing.assert_allclose(
        in_frame(delta, T)[0, SLICES["grasp"]][3:], rotation_vector(Q @ R_w @ R_t.T @ Q.T), atol=1e-12
    )


@pytest.fixture(scope="module")
def two_cameras(tmp_path_factory):
    """pick_place seen by the front and the side camera, annotated from front's masks and from side's
    (written in front's frame)."""
    root = tmp_path_factory.mktemp("ds2") / "pick_place"
    env = GstvlaFetchEnvConfig(
        task="pick_place", observation_height=SIZE, observation_width=SIZE, cameras=["front", "side"]
    )
    record(
        RecordConfig(
            env=env, dataset=RecordDatasetConfig(repo_id="local/pp", root=str(root), video=False), episodes=2
        )
    )
    out = {}
    for cam in ("front", "side"):
        out[cam] = tmp_path_factory.mktemp("out2") / cam
        script.annotate(_cfg(root, out[cam], camera=cam, reference_camera="front"))
    return root, out


def test_another_cameras_masks_annotate_in_the_reference_cameras_frame(two_cameras):
    _, out = two_cameras
    front, side = (LeRobotDataset("local/pp", root=out[c]) for c in ("front", "side"))
    assert side.meta.features["observation.dacot"]["info"] == {"frame": "front"}
    f, s = (ds.hf_dataset.with_format("numpy") for ds in (front, side))
    vf, vs = np.stack(f["observation.dacot"]), np.stack(s["observation.dacot"])
    ok_f, ok_s = np.stack(f["observation.dacot_valid"]), np.stack(s["observation.dacot_valid"])
    # c4 comes from the gripper's poses only: moved from side's frame it is front's own, to float32
    for w in WAYPOINTS:
        both = ok_f[:, SLICES[w]].all(1) & ok_s[:, SLICES[w]].all(1)
        assert both.sum() >= 20
        np.testing.assert_allclose(vs[both][:, SLICES[w]], vf[both][:, SLICES[w]], atol=1e-5)
    # c1 from side's masks and depth, in front's frame, against the simulator's cube centre there
    errors = []
    for i in np.flatnonzero(ok_s[:, 0]):
        true = camera_from_world(
            np.asarray(s["sim.object_poses"][i], np.float64)[0, :3],
            np.asarray(s["sim.camera_extrinsics.front"][i], np.float64),
        )
        errors.append(np.linalg.norm(vs[i, SLICES["centroid"]] - true))
    assert len(errors) >= 15 and np.median(errors) < 0.01


def test_a_policy_refuses_a_dacot_in_another_cameras_frame(two_cameras):
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig

    _, out = two_cameras
    features = dict(LeRobotDataset("local/pp", root=out["side"]).meta.features)
    features["observation.dacot"] = {**features["observation.dacot"], "info": {"frame": "side"}}
    cfg = GSTVLAConfig(stage=2, cameras=["front", "side"])
    cfg.input_features = {
        k: v for k, v in dataset_to_policy_features(features).items() if k.startswith("observation.")
    }
    with pytest.raises(ValueError, match=r"side camera's frame.*\(front, .*--reference_camera=front"):
        cfg.set_dataset_feature_metadata(features)
