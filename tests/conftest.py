"""Fixtures shared by the test files: the tiny policy config, the synthetic RGB-D datasets (made once per
session, read-only), and a runner for the LeRobot and plugin commands."""

from __future__ import annotations

import os

# Under pytest-xdist (`make test` runs two workers on a 2-core machine) each worker and every command it
# starts computes on one thread: two OpenMP pools of two threads each on two cores spin against each other.
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("OMP_NUM_THREADS", "1")

import subprocess
from pathlib import Path

import pytest
from paths import CLI_ENV, REPO
from synthetic_data import FPS, REPO_ID, make_dataset


@pytest.fixture(scope="session")
def tiny_config():
    """``tiny_config(**overrides)``: the tiny preset on the CPU, never pushed to the Hub."""
    from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig

    def make(**overrides):
        return GSTVLAConfig.tiny(**{"device": "cpu", "push_to_hub": False, **overrides})

    return make


@pytest.fixture(scope="session")
def run_cli():
    """``run_cli(cmd, timeout=600, cwd=REPO, env=None)``: run a command, assert it exits 0 (showing the
    tail of its output if not), return stdout + stderr."""

    def run(cmd: list[str], timeout: int = 600, cwd: Path = REPO, env: dict | None = None) -> str:
        proc = subprocess.run(
            [str(c) for c in cmd],
            env={**CLI_ENV, **(env or {})},
            cwd=cwd,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
        assert proc.returncode == 0, (
            f"{' '.join(map(str, cmd))}\n--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-6000:]}"
        )
        return proc.stdout + proc.stderr

    return run


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory) -> Path:
    """The synthetic RGB-D dataset with DA-CoT targets, 2 episodes of 12 frames (tests must not write to it)."""
    root = tmp_path_factory.mktemp("synthetic") / "synthetic"
    make_dataset(root, episodes=2, frames=12)
    return root


@pytest.fixture(scope="session")
def synthetic_train(synthetic_root):
    """:func:`synthetic_root` read as training reads it: depth in metres, 10-step action chunks."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(
        REPO_ID,
        root=synthetic_root,
        depth_output_unit="m",
        delta_timestamps={"action": [i / FPS for i in range(10)]},
    )
