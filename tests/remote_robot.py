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
H, W, FPS = 48, 64, 10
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

    from lerobot_gstvla.configuration_gstvla import GSTVLAConfig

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
    """lerobot-rollout (LeRobot's own CLI entry, after importing the fake robot) on the remote server."""
    boot = (
        f"import sys; sys.path.insert(0, {str(TESTS)!r}); import fake_so101; "
        "from lerobot.scripts.lerobot_rollout import main; main()"
    )
    return [
        sys.executable,
        "-c",
        boot,
        "--strategy.type=base",
        "--inference.type=remote",
        f"--inference.endpoint=tcp/127.0.0.1:{port}",
        f"--inference.deployment={DEPLOYMENT}",
        f"--inference.semantics={SEMANTICS}",
        "--inference.chunk_merge=append",
        "--robot.type=fake_so101_rgbd_packed_depth",
        f"--robot.log={log}",
        f"--task={TASK}",
        f"--duration={duration}",
        f"--fps={FPS}",
        *extra,
    ]


def sent_actions(log: Path) -> list[dict]:
    """The commands the fake robot received, in order (its JSON lines)."""
    if not log.exists():
        return []
    return [json.loads(line) for line in log.read_text().splitlines() if line.strip()]


def as_array(actions: list[dict]) -> np.ndarray:
    return np.array([[a[k] for k in JOINTS] for a in actions], dtype=np.float64).reshape(-1, len(JOINTS))
