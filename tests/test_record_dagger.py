"""gstvla-record --policy.path: a trained policy drives the env and the scripted expert labels every frame
(DAgger in simulation)."""

import json

import numpy as np
import pytest
from synthetic_data import save_untrained_checkpoint

pytest.importorskip("mujoco")

from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

from lerobot_gstvla.envs.configs import GstvlaFetchEnvConfig  # noqa: E402
from lerobot_gstvla.envs.experts import STEP_M  # noqa: E402
from lerobot_gstvla.envs.fetch import GstvlaFetchEnv  # noqa: E402
from lerobot_gstvla.scripts.record import (  # noqa: E402
    PROGRESS_FILE,
    PolicyDriver,
    RecordConfig,
    RecordDatasetConfig,
    record,
    run_episode,
)

SIZE = 64


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, tiny_config):
    """A tiny GST-VLA checkpoint (untrained weights, processors fitted to a one-episode reach recording):
    what is tested is who acts and who labels, not how well the policy acts."""
    root = tmp_path_factory.mktemp("ds") / "reach"
    record(
        RecordConfig(
            env=GstvlaFetchEnvConfig(task="reach", observation_height=SIZE, observation_width=SIZE),
            dataset=RecordDatasetConfig(repo_id="local/reach", root=str(root), video=False),
            episodes=1,
            segmentation=False,
        )
    )
    ds = LeRobotDataset("local/reach", root=root, depth_output_unit="m")
    cfg = tiny_config()
    out = save_untrained_checkpoint(cfg, ds, tmp_path_factory.mktemp("ckpt"))
    cfg.pretrained_path = out
    return cfg


def _reach_label(frame) -> np.ndarray:
    """ReachExpert by hand: 0.8 of the gap to the goal per 5 cm action unit, clipped; the gripper 0."""
    ee, goal = frame["sim.ee_pose"][:3], frame["sim.goal"]
    return np.append(np.clip(0.8 * (goal - ee) / STEP_M, -1, 1), 0.0)


def test_the_policy_acts_and_the_expert_labels_every_frame(checkpoint):
    from lerobot_gstvla.scripts.interrupt import StopRequest

    driver = PolicyDriver(checkpoint, GstvlaFetchEnvConfig(task="reach"))
    env = GstvlaFetchEnv("reach", observation_height=SIZE, observation_width=SIZE)
    try:
        with StopRequest() as stop:
            episode = [
                run_episode(env, "reach", 5, False, stop, 0, **kw)
                for kw in ({}, {"driver": driver}, {"driver": driver, "expert_fraction": 1.0})
            ]
    finally:
        env.close()
    (expert, expert_ok), (driven, _), (mixed, mixed_ok) = episode
    assert expert_ok and 2 <= len(expert) < 10  # the expert alone reaches the goal in a few steps
    # the untrained policy moves elsewhere: its path leaves the expert's after the first action
    path = np.array([f["sim.ee_pose"][:3] for f in driven])
    assert np.linalg.norm(path[1] - expert[1]["sim.ee_pose"][:3]) > 0.005
    assert len(driven) > len(expert)
    for f in driven:  # each label is the expert's answer to the state the policy reached
        np.testing.assert_allclose(f["action"], _reach_label(f), atol=1e-5)
    # beta = 1: the expert's action is executed at every step, so the episode is the expert's own
    assert mixed_ok and len(mixed) == len(expert)
    for a, b in zip(expert, mixed, strict=True):
        np.testing.assert_array_equal(a["action"], b["action"])
        np.testing.assert_allclose(a["sim.ee_pose"], b["sim.ee_pose"], atol=1e-6)


def test_recovery_steps_hand_over_to_the_expert_and_record_its_own_episode(checkpoint):
    from lerobot_gstvla.scripts.interrupt import StopRequest

    driver = PolicyDriver(checkpoint, GstvlaFetchEnvConfig(task="reach"))
    env = GstvlaFetchEnv("reach", observation_height=SIZE, observation_width=SIZE)
    try:
        with StopRequest() as stop:
            (expert, _), (recovery, ok) = (
                run_episode(env, "reach", 9, False, stop, 0, **kw)
                for kw in ({}, {"driver": driver, "recovery_steps": 4})
            )
    finally:
        env.close()
    handover = np.random.default_rng(9).integers(1, 5)  # the policy's steps, drawn from the episode's seed
    assert 1 <= handover <= 4 and ok
    # the recording starts where the untrained policy left the gripper, not at the reset
    start = recovery[0]["sim.ee_pose"][:3]
    assert np.linalg.norm(start - expert[0]["sim.ee_pose"][:3]) > 0.005
    # from there the expert acts: each frame's label is its formula, and the gripper closes in on the goal
    gaps = [np.linalg.norm(f["sim.goal"] - f["sim.ee_pose"][:3]) for f in recovery]
    assert all(b < a for a, b in zip(gaps, gaps[1:], strict=False))
    for f in recovery:
        np.testing.assert_allclose(f["action"], _reach_label(f), atol=1e-5)


def test_recovery_steps_need_a_policy_and_exclude_the_expert_fraction(checkpoint):
    with pytest.raises(ValueError, match="give --policy.path too"):
        RecordConfig(env=GstvlaFetchEnvConfig(task="reach"), recovery_steps=3)
    with pytest.raises(ValueError, match="choose one"):
        RecordConfig(
            env=GstvlaFetchEnvConfig(task="reach"), policy=checkpoint, recovery_steps=3, expert_fraction=0.5
        )


def test_the_command_reads_policy_path_and_resumes_with_it(checkpoint, run_cli, tmp_path):
    from paths import BIN

    root = tmp_path / "dagger"
    run_cli(
        [
            BIN / "gstvla-record",
            "--env.type=gstvla_fetch",
            "--env.task=reach",
            f"--env.observation_height={SIZE}",
            f"--env.observation_width={SIZE}",
            "--env.episode_length=6",  # the untrained policy would wander for 50 steps
            f"--policy.path={checkpoint.pretrained_path}",
            "--expert_fraction=0.5",
            "--keep_failed=true",
            "--episodes=1",
            "--segmentation=false",
            "--dataset.repo_id=local/dagger",
            f"--dataset.root={root}",
            "--dataset.video=false",
        ]
    )
    settings = json.loads((root / PROGRESS_FILE).read_text())["settings"]
    assert settings["policy"] == str(checkpoint.pretrained_path) and settings["expert_fraction"] == 0.5
    ds = LeRobotDataset("local/dagger", root=root, depth_output_unit="m")
    assert ds.meta.total_episodes == 1 and 1 <= len(ds) <= 6
    for i in range(len(ds)):
        f = {k: v.numpy() for k, v in ds[i].items() if k in ("action", "sim.ee_pose", "sim.goal")}
        np.testing.assert_allclose(f["action"], _reach_label(f), atol=1e-5)


def test_expert_fraction_needs_a_policy():
    with pytest.raises(ValueError, match="give --policy.path too"):
        RecordConfig(env=GstvlaFetchEnvConfig(task="reach"), expert_fraction=0.5)
