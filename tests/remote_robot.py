"""Helpers of the remote-robot tests: a tiny GST-VLA checkpoint for the SO-101 + RealSense layout,
``gstvla-serve`` for it on 127.0.0.1, and LeRobot's own ``lerobot-rollout --inference.type=remote`` driving
the fake SO-101 of :mod:`fake_so101` with the package's packed-depth layer."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from lerobot_layouts import SO101_MOTORS
from paths import BIN

TESTS = Path(__file__).resolve().parent
DEPLOYMENT, SEMANTICS, TASK = "gstvla-so101", "so101-rgbd-v1", "pick up the red cube"
# 5 actions per second: a chunk's slice (5 actions) lasts 1 s, room for the turnaround of a tiny policy on
# two busy CPU cores (0.17 s mean, 0.6 s worst at 10 Hz beside a training)
H, W, FPS = 48, 64, 5
STARVATION_GRACE_S = 2.0  # LeRobot holds up to this long for a late chunk before it stops (default 1 s)
# the D435 dump's 640x480 Color K at a tenth (docs/own_data.md, Tested)
K_FRONT = [[61.525, 0.0, 32.175], [0.0, 61.55, 24.15], [0.0, 0.0, 1.0]]
JOINTS = [f"{m}.pos" for m in SO101_MOTORS]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_checkpoint(tmp: Path) -> Path:
    """A tiny GST-VLA for the SO-101 + RealSense recording (lerobot_layouts.so101_realsense_dataset), its
    processors run once on a training batch (the reference depth), its flow sampled without noise
    (sample_noise_scale 0) so that a remote and a local chunk of the same observation are comparable."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot_layouts import so101_realsense_dataset

    from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig

    so101_realsense_dataset(tmp / "data", episodes=1, frames=4, height=H, width=W, video=False)
    ds = LeRobotDataset("local/so101_realsense", root=tmp / "data")
    torch.manual_seed(0)
    cfg = GSTVLAConfig.tiny(device="cpu", push_to_hub=False, intrinsics={"front": K_FRONT})
    cfg.expert = replace(cfg.expert, sample_noise_scale=0.0)
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    pre(next(iter(torch.utils.data.DataLoader(ds, batch_size=2))))
    ckpt = tmp / "ckpt"
    for part in (policy, pre, post):
        part.save_pretrained(ckpt)
    return ckpt


def server_yaml(
    ckpt: Path, port: int, path: Path, depth_name: str = "observation.images.front_depth_packed"
) -> Path:
    """lerobot-policy-server's YAML for the SO-101 deployment: RGB, the packed depth, the joints."""
    names = json.dumps(JOINTS)
    lines = [
        f"deployment: {DEPLOYMENT}",
        f"model: {{repo_or_path: {ckpt}, device: cpu}}",
        f"semantics: {SEMANTICS}",
        "features:",
        f"  - {{name: observation.images.front, shape: [{H}, {W}, 3], dtype: uint8, kind: rgb, semantics: {SEMANTICS}}}",
        f"  - {{name: {depth_name}, shape: [{H}, {W}, 3], dtype: uint8, kind: rgb, semantics: {SEMANTICS}}}",
        f"  - {{name: observation.state, shape: [6], dtype: float32, names: {names}, semantics: {SEMANTICS}}}",
        f"action_feature: {{name: action, shape: [6], dtype: float32, names: {names}, semantics: {SEMANTICS}}}",
        f"execution: {{supported_modes: [chunk], action_fps: {FPS}, warmup_calls: 1}}",
        f'zenoh: {{listen_endpoints: ["tcp/127.0.0.1:{port}"]}}',
    ]
    path.write_text("\n".join(lines) + "\n")
    return path


class Server:
    """gstvla-serve in a subprocess; ``wait_ready`` until its log says it serves."""

    def __init__(self, yaml: Path, log: Path):
        self.yaml, self.log_path = yaml, log
        self.start()

    def start(self) -> None:
        self.log = open(self.log_path, "a")  # noqa: SIM115  (held by the process, closed in stop)
        self.proc = subprocess.Popen(
            [str(BIN / "gstvla-serve"), f"--config_path={self.yaml}"],
            env={**os.environ, "HF_HUB_OFFLINE": "1"},
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )

    def wait_ready(self, timeout_s: float = 240.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"gstvla-serve exited {self.proc.returncode}:\n{self.text()[-3000:]}")
            if "warmed up; serving" in self.text():
                time.sleep(1.0)  # the queryable is declared right after the log line
                return
            time.sleep(0.5)
        raise AssertionError(f"gstvla-serve not ready after {timeout_s} s:\n{self.text()[-3000:]}")

    def text(self) -> str:
        return self.log_path.read_text() if self.log_path.exists() else ""

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait(timeout=30)
        self.log.close()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.log.close()


def rollout_cmd(port: int, log: Path, *extra: str, duration: float = 6.0) -> list[str]:
    """lerobot-rollout (LeRobot's own CLI entry, after importing the fake robot) on the remote server;
    ``duration`` 0 with ``--strategy.type=episodic`` among ``extra`` records episodes instead."""
    boot = (
        f"import sys; sys.path.insert(0, {str(TESTS)!r}); import fake_so101; "
        "from lerobot.scripts.lerobot_rollout import main; main()"
    )
    strategy = [] if any(e.startswith("--strategy.type") for e in extra) else ["--strategy.type=base"]
    return [
        sys.executable,
        "-c",
        boot,
        *strategy,
        "--inference.type=remote",
        f"--inference.endpoint=tcp/127.0.0.1:{port}",
        f"--inference.deployment={DEPLOYMENT}",
        f"--inference.semantics={SEMANTICS}",
        "--inference.chunk_merge=append",
        f"--inference.action_starvation_grace_s={STARVATION_GRACE_S}",
        "--robot.type=fake_so101_rgbd_packed_depth",
        f"--robot.log={log}",
        f"--task={TASK}",
        *([f"--duration={duration}"] if duration else []),
        f"--fps={FPS}",
        *extra,
    ]


def recording_flags(root: Path, episode_s: float = 3.0) -> list[str]:
    """LeRobot's episodic strategy: episodes of ``episode_s`` written to ``root`` as images (no video)."""
    return [
        "--strategy.type=episodic",
        "--dataset.repo_id=local/rollout_so101",
        f"--dataset.root={root}",
        f"--dataset.single_task={TASK}",
        f"--dataset.episode_time_s={episode_s}",
        "--dataset.reset_time_s=0",
        "--dataset.num_episodes=50",
        "--dataset.video=false",
        "--dataset.push_to_hub=false",
        f"--dataset.fps={FPS}",
    ]


def assert_only_hold_and_return(actions: list[dict], since: float, initial: np.ndarray) -> np.ndarray:
    """Every command from time ``since`` on lies on the straight line from the first of them back to the
    robot's initial joints, never moving away, the last at the initial joints: a hold (repeats) and
    LeRobot's return to the initial position, nothing a policy computed (or, if none came after ``since``,
    the last command was the initial joints). Returns those commands."""
    after = as_array([a for a in actions if a["t"] >= since])
    if not len(after):  # the return had ended by then
        np.testing.assert_allclose(as_array(actions[-1:])[0], initial, atol=1e-6)
        return after
    start = after[0] - initial
    if np.abs(start).max() < 1e-9:
        np.testing.assert_allclose(after, np.broadcast_to(initial, after.shape), atol=1e-6)
        return after
    remaining = (after - initial) @ start / (start @ start)  # 1 at the start, 0 at the initial joints
    np.testing.assert_allclose(after, initial + remaining[:, None] * start, atol=1e-4)
    assert (np.diff(remaining) <= 1e-6).all() and abs(remaining[-1]) < 1e-6, remaining
    return after


def sent_actions(log: Path) -> list[dict]:
    """The commands the fake robot received, in order."""
    return [e for e in log_entries(log) if "obs" not in e]


def log_entries(log: Path) -> list[dict]:
    """Everything the fake robot logged: commands and observations (``{"obs": tick, "fault": ...}``)."""
    if not log.exists():
        return []
    return [json.loads(line) for line in log.read_text().splitlines() if line.strip()]


def first_fault_time(log: Path) -> float:
    return next(e["t"] for e in log_entries(log) if e.get("fault"))


def as_array(actions: list[dict]) -> np.ndarray:
    return np.array([[a[k] for k in JOINTS] for a in actions], dtype=np.float64).reshape(-1, len(JOINTS))
