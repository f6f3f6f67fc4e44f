"""gstvla-record --policy.path: a trained policy drives the env and the scripted expert labels every frame
(DAgger in simulation)."""

import json

import numpy as np
import pytest
from synthetic_data import save_untrained_checkpoint

pytest.importorskip("mujoco")

from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

from lerobot_gstvla.envs.configs import GstvlaFetchEnvConfig  # noqa: E402
from lerobot_gstvla.envs.experts import STEP_M, make_expert  # noqa: E402
from lerobot_gstvla.envs.fetch import GstvlaFetchEnv  # noqa: E402
from lerobot_gstvla.envs.rollout import PolicyDriver  # noqa: E402
from lerobot_gstvla.scripts.record import (  # noqa: E402
    PROGRESS_FILE,
    RecordConfig,
    RecordDatasetConfig,
    record,
    run_episode,
)

SIZE = 64
ENV_FLAGS = [
    "--env.type=gstvla_fetch",
    "--env.task=reach",
    f"--env.observation_height={SIZE}",
    f"--env.observation_width={SIZE}",
]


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
            *ENV_FLAGS,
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


class _Spy:
    """Wraps a driver: counts its calls and keeps the observations it was given."""

    def __init__(self, driver=None):
        self.driver, self.seen = driver, []

    def reset(self):
        if self.driver is not None:
            self.driver.reset()

    def act(self, obs, task):
        self.seen.append(obs)
        return self.driver.act(obs, task) if self.driver is not None else np.zeros(4)


def test_handover_runs_the_expert_first_then_the_policy(checkpoint):
    from lerobot_gstvla.experiments.handover import rollout

    env = GstvlaFetchEnv("reach", observation_height=SIZE, observation_width=SIZE, episode_length=10)
    try:
        # the expert for every step: the expert's success, and the policy is never asked
        driver = PolicyDriver(checkpoint, GstvlaFetchEnvConfig(task="reach"))
        spy = _Spy(driver)
        assert rollout(env, spy, 5, 50, False) and spy.seen == []
        env.reset(seed=5)
        after_expert = env.step(make_expert_action(env))[0]["agent_pos"]
        # K = 1: the policy's first observation is the state the expert's first step reached
        spy = _Spy(driver)
        rollout(env, spy, 5, 1, False)
        np.testing.assert_array_equal(spy.seen[0]["agent_pos"], after_expert)
        assert 1 <= len(spy.seen) <= 9  # every later step, until the episode ends
    finally:
        env.close()


def make_expert_action(env):
    return make_expert(env.task).act(env.sim_state())


def test_handover_hides_the_velocities_of_the_state():
    from lerobot_gstvla.experiments.handover import VELOCITY_DIMS, rollout

    env = GstvlaFetchEnv("reach", obs_type="agent_pos", episode_length=4)
    try:
        spy = _Spy()  # holds still: what is checked is the state it is shown
        assert not rollout(env, spy, 3, 2, True)
        shown = spy.seen[0]["agent_pos"]
        env.reset(seed=3)
        for _ in range(2):
            state = env.step(make_expert_action(env))[0]["agent_pos"]
    finally:
        env.close()
    assert np.abs(state[[3, 4, 5]]).max() > 0.1  # after two expert steps the gripper moves...
    assert (
        VELOCITY_DIMS == [3, 4, 5, 7] and (shown[VELOCITY_DIMS] == 0).all()
    )  # ...but the policy is shown it at rest
    np.testing.assert_array_equal(shown[[0, 1, 2, 6]], state[[0, 1, 2, 6]])
    assert len(spy.seen) == 2  # steps 2 and 3 of the 4


def test_handover_command_writes_the_table(checkpoint, run_cli, tmp_path):
    import sys

    out = tmp_path / "handover.json"
    run_cli(
        [
            sys.executable,
            "-m",
            "lerobot_gstvla.experiments.handover",
            *ENV_FLAGS,
            "--env.episode_length=6",
            f"--policy.path={checkpoint.pretrained_path}",
            "--expert_steps=[50]",
            "--episodes=2",
            f"--out={out}",
        ]
    )
    table = json.loads(out.read_text())["success"]["50"]
    # the expert acts throughout: both episodes succeed, as the scripted expert does on every seed
    assert table["reach"]["n_episodes"] == 2 and table["reach"]["pc_success"] == 100.0
    assert table["overall"]["pc_success"] == 100.0 and table["reach"]["pc_success_ci95"][1] == 100.0
    with pytest.raises(ValueError, match="--env.state_velocity=false leaves out"):
        from lerobot_gstvla.experiments.handover import HandoverConfig

        HandoverConfig(
            env=GstvlaFetchEnvConfig(task="reach", state_velocity=False),
            policy=checkpoint,
            hide_velocity=True,
        )
