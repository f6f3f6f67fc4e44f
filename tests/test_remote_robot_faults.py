"""Faults in the loop of ``lerobot-rollout --inference.type=remote`` with GST-VLA on ``gstvla-serve``, each
with what the robot then receives. LeRobot 0.7.1's remote engine ends a rollout on any fault: it revokes
the queued policy actions, holds the robot (resends its last joint targets) and returns it along a
straight line to the joints it had when it connected; the process exits with status 1 and the error.
A fault on the robot's side (a camera without depth) ends the loop at once, and the return, which reads
the robot again, fails as well: the arm stays at its last target. Each test checks that,
from a bounded time after the fault on, the robot receives only that hold and that return
(``assert_only_hold_and_return``), and that no command is non-finite."""

from __future__ import annotations

import os
import shutil
import subprocess
import time

import numpy as np
import pytest
import torch
from paths import BIN
from remote_robot import (
    FPS,
    STARVATION_GRACE_S,
    TASK,
    Server,
    as_array,
    assert_only_hold_and_return,
    first_fault_time,
    free_port,
    log_entries,
    make_checkpoint,
    recording_flags,
    rollout_cmd,
    sent_actions,
    server_yaml,
)

import lerobot_policy_gstvla  # noqa: F401

ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}
INITIAL = np.zeros(6)  # the fake robot's joints when it connects
# LeRobot's engine faults on the first failed request: the chunk in flight and one turnaround
DEPTH_FAULT_BOUND_S = 1.5


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("faults"))


@pytest.fixture(scope="module")
def served(ckpt, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("faults_server")
    port = free_port()
    server = Server(server_yaml(ckpt, port, tmp / "server.yaml"), tmp / "server.log")
    try:
        server.wait_ready()
        yield tmp, port
    finally:
        server.stop()


def run(cmd, timeout: float = 240) -> tuple[int, str]:
    out = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=timeout)
    return out.returncode, out.stdout + out.stderr


def policy_actions_before(actions, t):
    return as_array([a for a in actions if a["t"] < t])


@pytest.mark.parametrize(
    "fault,message",
    [
        ("zero", "observation.images.front_depth: image 0 has 0.00% valid depth pixels"),
        ("nan", "observation.images.front_depth: image 0 has 0.00% valid depth pixels"),
        ("missing", "camera 'front' delivered no depth frame (front_depth missing"),
        ("stop", "front: timed out waiting for a depth frame"),
    ],
)
def test_a_depth_fault_stops_the_robot_with_an_error_naming_the_camera(served, fault, message):
    tmp, port = served
    log = tmp / f"{fault}.jsonl"
    code, text = run(rollout_cmd(port, log, f"--robot.fault={fault}", "--robot.fault_tick=10", duration=30))
    assert code == 1 and message in text, text[-3000:]
    actions = sent_actions(log)
    assert np.isfinite(as_array(actions)).all()
    t_fault = first_fault_time(log)
    moved = policy_actions_before(actions, t_fault)
    assert np.abs(moved).max() > 0.1  # the policy drove the robot before the fault
    faulty = [e for e in log_entries(log) if e.get("fault")]
    if fault in ("zero", "nan"):  # refused by the policy on the server; the loop stops on the next ticks
        assert len(faulty) <= 1 + FPS * DEPTH_FAULT_BOUND_S
        assert_only_hold_and_return(actions, t_fault + DEPTH_FAULT_BOUND_S, INITIAL)
    else:
        # the robot's own observation fails: the loop ends on it, and LeRobot's return to the initial joints,
        # which reads the robot once more, fails too: no command at all after the fault, the arm stays at its
        # last target
        assert len(faulty) <= 2 and faulty[-1]["t"] - t_fault < 1.0 / FPS
        assert not [a for a in actions if a["t"] >= t_fault]


def test_a_lossy_image_encoding_is_refused_at_admission(served):
    tmp, port = served
    log = tmp / "jpeg.jsonl"
    code, text = run(rollout_cmd(port, log, "--inference.encoding=jpeg"))
    assert code == 1, text[-3000:]
    assert "observation.images.front_depth_packed carries depth in the bytes of an RGB image" in text
    assert "--inference.encoding=raw" in text
    assert not sent_actions(log)  # refused before the robot connects


def test_a_robot_whose_features_differ_is_refused_at_admission_with_their_names(served):
    tmp, port = served
    log = tmp / "camera.jsonl"
    code, text = run(rollout_cmd(port, log, "--robot.camera=top"))
    assert code == 1 and "Remote observation features differ" in text, text[-3000:]
    assert "observation.images.front_depth_packed" in text and "observation.images.top_depth_packed" in text
    assert not sent_actions(log)


@pytest.mark.parametrize(
    "edit,named",
    [
        (("observation.images.front,", "observation.images.wrist,"), "observation.images.wrist"),
        (
            ("shape: [6], dtype: float32, names: [", 'shape: [7], dtype: float32, names: ["base.pos", '),
            "(7,)",
        ),
    ],
    ids=["camera name", "state width"],
)
def test_a_server_whose_features_differ_from_the_checkpoint_does_not_start(ckpt, tmp_path, edit, named):
    yaml = server_yaml(ckpt, free_port(), tmp_path / "server.yaml")
    text = yaml.read_text()
    assert edit[0] in text
    yaml.write_text(text.replace(edit[0], edit[1], 1))
    code, out = run([str(BIN / "gstvla-serve"), f"--config_path={yaml}"], timeout=180)
    assert code != 0 and named in out, out[-3000:]
    assert "must be this policy's input features" in out or "GST-VLA needs a tensor of shape (6,)" in out


def test_a_checkpoint_giving_non_finite_actions_is_never_served(ckpt, tmp_path):
    """Action statistics near float32's limit (a corrupted checkpoint whose tensors are all finite, so the
    loader takes it): the unnormalised chunk overflows to inf. gstvla-serve's warm-up runs LeRobot's
    runner, which refuses non-finite actions, so the server stops before any robot can connect."""
    from safetensors.torch import load_file, save_file

    bad = tmp_path / "ckpt"
    shutil.copytree(ckpt, bad)
    path = bad / "policy_postprocessor_step_0_unnormalizer_processor.safetensors"
    stats = load_file(path)
    stats["action.mean"] = torch.full_like(stats["action.mean"], 3e38)
    stats["action.std"] = torch.full_like(stats["action.std"], 3e38)
    save_file(stats, path)
    yaml = server_yaml(bad, free_port(), tmp_path / "server.yaml")
    code, text = run([str(BIN / "gstvla-serve"), f"--config_path={yaml}"], timeout=180)
    assert code != 0 and "returned non-finite or non-floating actions" in text, text[-3000:]
    assert "warmed up; serving" not in text


@pytest.mark.parametrize("restart", [False, True], ids=["killed", "restarted"])
def test_a_server_that_dies_mid_episode_stops_the_robot_and_keeps_the_recorded_episodes(
    ckpt, tmp_path, restart
):
    port = free_port()
    server = Server(server_yaml(ckpt, port, tmp_path / "server.yaml"), tmp_path / "server.log")
    log, root = tmp_path / "actions.jsonl", tmp_path / "rollout"
    try:
        server.wait_ready()
        proc = subprocess.Popen(
            rollout_cmd(port, log, *recording_flags(root, episode_s=3.0), duration=0),
            env=ENV,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        deadline = time.monotonic() + 180
        # once the first episode is saved (its episodes file written), and a second begun
        while not list((root / "meta" / "episodes").rglob("*.parquet")) and time.monotonic() < deadline:
            assert proc.poll() is None, proc.stdout.read()[-3000:]
            time.sleep(0.1)
        # into the second episode: killed before its first frame, LeRobot's episodic strategy fails on saving
        # the empty episode ("You must add one or several frames") instead of reporting the server
        time.sleep(2.0)
        t_kill = time.monotonic()
        server.kill()
        if restart:
            server.start()  # the same deployment on the same port, a new instance
        out, _ = proc.communicate(timeout=60)
        t_exit = time.monotonic()
    finally:
        server.stop()
    assert proc.returncode == 1, out[-3000:]
    assert "Remote inference stopped" in out and "gstvla-so101" in out, out[-3000:]
    # the chunk already queued (1 s), LeRobot's starvation grace, then its hold and return; the rest is
    # room for two busy cores (a test worker beside this one)
    bound = 1.0 + STARVATION_GRACE_S + 6.0
    actions = sent_actions(log)
    assert np.isfinite(as_array(actions)).all()
    assert_only_hold_and_return(actions, t_kill + bound, INITIAL)
    assert t_exit - t_kill < 45
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/rollout_so101", root=root)
    assert ds.meta.total_episodes >= 1 and ds.meta.total_frames >= 3 * FPS - 1
    frame = ds[0]
    assert frame["observation.images.front_depth"].shape == (1, 48, 64)  # the depth map, in LeRobot's layout
    assert frame["task"] == TASK
