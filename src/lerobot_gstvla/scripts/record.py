"""``gstvla-record``: record scripted-expert demonstrations of a Fetch RGB-D task, or of Meta-World with
its own scripted policies, as a LeRobotDataset v3.

    gstvla-record --env.type=gstvla_fetch --env.task=pick_place --episodes=50 \\
        --dataset.repo_id=local/fetch_pick_place --dataset.root=DIR
    gstvla-record --env.type=gstvla_metaworld --env.task=mt10 --episodes=100 \\
        --dataset.repo_id=local/mt10 --dataset.root=DIR    # layout: scripts/record_metaworld.py

Every frame holds the policy inputs (RGB; depth as LeRobot's recorder writes a RealSense,
``observation.images.<cam>_depth`` in uint16 millimetres with 0 = invalid; intrinsics; state), the expert's action, the instruction as the task, and the simulator ground truth that offline
DA-CoT annotation needs under ``sim.*`` keys (see docs/simulation.md for keys and conventions).

``--env.cameras='[front,wrist]'`` records every camera the same way (``observation.images.<cam>``,
``observation.images.<cam>_depth``, ``observation.intrinsics.<cam>``, ``sim.camera_extrinsics.<cam>``,
``sim.segmentation.<cam>``) and, with several cameras, each camera's per-frame pose as an observation,
``observation.extrinsics.<cam>`` (the wrist camera moves with the gripper). One camera records exactly the
keys it always has.

``--env.task`` may list several tasks (``--env.task=reach,push,pick_place,pick_color``): the kept
episodes then cycle through them, so one multi-task dataset holds every instruction; object arrays
are padded to the task with the most objects, with ``sim.object_valid`` marking the real ones.
``--task_weights='{reach: 4}'`` visits a task that many times per cycle (the others once): reach's
expert succeeds in 3-5 steps against 15-30 for the cube tasks, so four reach episodes per cycle give
reach about as many frames as pick_place or pick_color.

Episode ``k`` of a run is the env reset with seed ``--seed + k``. Only successful episodes are kept
unless ``--keep_failed=true``. Restarting with the same root resumes: the seeds already tried are
skipped (``meta/gstvla_record.json``), so episodes are neither duplicated nor lost; Ctrl-C (SIGINT) or
SIGTERM drops only the episode in progress, finalizes the dataset and exits with status 130. Each saved
episode is durable (:mod:`lerobot_gstvla.data.writer`): after a hard kill the dataset loads with every
episode saved before it, and the same command resumes.

Two settings make the demonstrations cover what a learned policy meets (both off by default):

- ``--hold_steps=N`` records N more frames after the success step, with the expert holding the goal.
  An episode that ends at its first success has no action targets after it, so a policy that executes
  an action chunk open-loop learns nothing for the chunk's tail near the goal (on reach, whose expert
  succeeds in 3-5 steps, most of the chunk); the hold frames are the expert's own answer there.
- ``--action_noise=S`` executes the expert's displacement plus Gaussian noise of standard deviation S
  (action units, 1 = 5 cm) while recording the expert's clean action at the state actually reached
  (noise injection in the manner of DART, Laskey et al. 2017): the data then shows how the expert
  corrects small deviations, the states a learned policy drifts into. The gripper command is not noised;
  the noise of episode ``k`` is seeded by its env seed, so a recording is reproducible.

``--policy.path=CKPT`` records DAgger data (Ross et al., 2011) in simulation, the scripted expert as the
teacher: the trained policy drives the env, run as ``lerobot-eval`` runs it (its processors, its action
queue), and every frame records the expert's action at the state the policy reached, so the dataset
holds the states the policy itself drifts into, each with the expert's correction. ``--expert_fraction=B``
executes the expert's action instead of the policy's on a fraction B of the steps (DAgger's beta; seeded
by the episode, as the noise). A policy-driven episode is kept by the same rule as an expert one (its
success), so a DAgger recording usually sets ``--keep_failed=true``: the failures are the states the
policy needs to learn from, and their labels are the expert's all the same.

``--recovery_steps=N`` (with ``--policy.path``) records recovery demonstrations instead: the policy acts
alone for the first k steps of an episode (k drawn from 1..N, seeded by the episode), unrecorded, then the
expert takes over and the episode is recorded from there. Every frame then shows a state the policy
drove to, and the actions after it are the expert's own, so an action chunk of the data is a plan the
expert follows from that state; the relabelled rollouts above pair each frame with the expert's labels
at the states the mixed rollout reached next, which no single plan connects. An episode the policy ends
(success or time limit) before the hand-over records nothing, and one the expert finishes in a single
step is not kept (LeRobot cannot aggregate a 1-frame episode's statistics).
"""

import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from lerobot.configs import parser
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig
from tqdm import tqdm

import lerobot_policy_gstvla  # noqa: F401  (registers --env.type=gstvla_fetch)
from lerobot_gstvla.data.depth import depth_as_recorded
from lerobot_gstvla.data.writer import COMMIT_EVERY, EpisodeWriter, camera_features
from lerobot_gstvla.envs.configs import CAMERA, GstvlaFetchEnvConfig, GstvlaMetaworldEnvConfig
from lerobot_gstvla.envs.experts import make_expert
from lerobot_gstvla.envs.fetch import GstvlaFetchEnv
from lerobot_gstvla.envs.rollout import PolicyDriver
from lerobot_gstvla.envs.tasks import FPS, GOAL_MARKER_RADIUS
from lerobot_gstvla.keys import (
    ACTION,
    OBS_STATE,
    SIM_EE_POSE,
    SIM_EXPERT_PHASE,
    SIM_GOAL,
    SIM_GRIPPER_OPEN,
    SIM_OBJECT_HALF_EXTENTS,
    SIM_OBJECT_POSES,
    SIM_OBJECT_VALID,
    SIM_SEED,
    SIM_TARGET_OBJECT,
    CameraKeys,
)
from lerobot_gstvla.scripts.interrupt import StopRequest

PROGRESS_FILE = "meta/gstvla_record.json"
MIN_EPISODE_FRAMES = 2  # a 1-frame episode's statistics have other shapes than LeRobot aggregates
MAX_GRIPPER_WIDTH = 0.1  # two Fetch fingers of 0.05 m travel each
ACTION_NAMES = ["dx_world", "dy_world", "dz_world", "gripper"]


@dataclass
class RecordDatasetConfig:
    repo_id: str = "local/fetch_pick_place"  # dataset id (local; nothing is pushed)
    root: str | None = None  # dataset directory; None = $HF_LEROBOT_HOME/<repo_id>
    video: bool = (
        True  # RGB and depth as videos (depth: LeRobot's 12-bit depth codec), else PNG / TIFF images
    )
    image_writer_threads: int = 2  # threads writing frame images to disk while the simulation runs


@dataclass
class RecordConfig:
    env: EnvConfig = field(default_factory=GstvlaFetchEnvConfig)
    dataset: RecordDatasetConfig = field(default_factory=RecordDatasetConfig)
    episodes: int = 50  # episodes to have in the dataset when the run ends
    seed: int = 0  # seed of the first episode; attempt k uses seed + k
    keep_failed: bool = False  # also keep episodes where the expert failed
    segmentation: bool = True  # write sim.segmentation.<cam> (one extra render pass per frame and camera)
    max_attempts: int | None = None  # give up after this many tries in total; None = 2 * episodes + 10
    hold_steps: int = 0  # frames recorded after the success step with the expert holding (module docstring)
    action_noise: float = 0.0  # std of the noise added to the executed displacement, action units (DART)
    # episodes per cycle of the named tasks (the others: 1), e.g. '{reach: 4}' (module docstring)
    task_weights: dict[str, int] = field(default_factory=dict)
    commit_every: int = COMMIT_EVERY  # episodes per durable commit: a kill loses at most the ones in memory
    # --policy.path=CKPT: a trained policy drives the env and the expert labels every frame (DAgger,
    # module docstring); None = the expert drives
    policy: PreTrainedConfig | None = None
    expert_fraction: float = 0.0  # with --policy.path: share of the steps that execute the expert's action
    # with --policy.path: the policy acts for the first 1..N steps, then the expert's recovery is recorded
    recovery_steps: int = 0

    def __post_init__(self):
        policy_path = parser.get_path_arg("policy")
        if policy_path:  # as lerobot-eval loads --policy.path, CLI overrides included
            overrides = parser.get_cli_overrides("policy") or []
            self.policy = PreTrainedConfig.from_pretrained(policy_path, cli_overrides=overrides)
            self.policy.pretrained_path = Path(policy_path)
        if self.policy is not None and self.policy.pretrained_path is None:
            raise ValueError("a policy that drives the recording must be trained: give --policy.path=CKPT")
        if not 0.0 <= self.expert_fraction <= 1.0:
            raise ValueError(f"--expert_fraction={self.expert_fraction} must be in [0, 1]")
        if self.expert_fraction > 0 and self.policy is None:
            raise ValueError(
                "--expert_fraction mixes the expert into a policy's rollout: give --policy.path too"
            )
        if self.recovery_steps < 0 or (self.recovery_steps and self.policy is None):
            raise ValueError(
                f"--recovery_steps={self.recovery_steps} must be >= 0, and > 0 needs the policy that acts "
                "before the hand-over: give --policy.path too"
            )
        if self.recovery_steps and self.expert_fraction:
            raise ValueError(
                "--recovery_steps records the expert after a hand-over, --expert_fraction relabels the mixed "
                "rollout: choose one"
            )
        unknown = sorted(set(self.task_weights) - set(self.env.tasks))
        if unknown:
            raise ValueError(
                f"--task_weights names {unknown}, which --env.task={self.env.task} does not list"
            )
        bad = {t: w for t, w in self.task_weights.items() if not isinstance(w, int) or w < 1}
        if bad:
            raise ValueError(f"--task_weights={bad}: every weight must be a whole number >= 1")
        if self.hold_steps < 0:
            raise ValueError(f"--hold_steps={self.hold_steps} must be >= 0")
        if not 0.0 <= self.action_noise <= 1.0:
            raise ValueError(f"--action_noise={self.action_noise} must be in [0, 1] (action units, 1 = 5 cm)")

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        """Lets LeRobot's parser read ``--policy.path=DIR`` (a checkpoint's config) as for lerobot-eval."""
        return ["policy"]


def dataset_features(envs: list[GstvlaFetchEnv], segmentation: bool, video: bool) -> dict:
    """LeRobot feature spec of a recording of ``envs`` (one per task, same cameras)."""
    h, w, n = envs[0].height, envs[0].width, max(e.scene.n_objects for e in envs)
    cameras = envs[0].cameras
    pose = {"dtype": "float32", "shape": (4, 4), "names": None}
    feats = {
        **{k: v for cam in cameras for k, v in camera_features(cam, h, w, video).items()},
        OBS_STATE: {
            "dtype": "float32",
            "shape": (len(envs[0].state_names),),
            "names": list(envs[0].state_names),
        },
        ACTION: {"dtype": "float32", "shape": (4,), "names": ACTION_NAMES},
        SIM_EE_POSE: {"dtype": "float32", "shape": (7,), "names": ["x", "y", "z", "qw", "qx", "qy", "qz"]},
        **{CameraKeys(cam).extrinsics: dict(pose) for cam in cameras},
        SIM_TARGET_OBJECT: {"dtype": "int64", "shape": (1,), "names": None},
        SIM_GOAL: {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
        SIM_GRIPPER_OPEN: {"dtype": "float32", "shape": (1,), "names": None},
        SIM_EXPERT_PHASE: {"dtype": "int64", "shape": (1,), "names": None},
        SIM_SEED: {"dtype": "int64", "shape": (1,), "names": None},
    }
    if n > 0:
        feats[SIM_OBJECT_POSES] = {"dtype": "float32", "shape": (n, 7), "names": None}
        feats[SIM_OBJECT_HALF_EXTENTS] = {"dtype": "float32", "shape": (n, 3), "names": None}
        feats[SIM_OBJECT_VALID] = {"dtype": "bool", "shape": (n,), "names": None}
    if segmentation:
        # the names of ids 1..n per instruction, read by gstvla-annotate (--locator=segmentation)
        labels = {text: names for e in envs for text, names in e.segmentation_labels().items()}
        for cam in cameras:
            feats[CameraKeys(cam).segmentation] = {
                "dtype": "uint8",
                "shape": (h, w),
                "names": None,
                "info": {"labels": labels},
            }
    if len(cameras) > 1:  # the policy's view of each camera's pose (the wrist camera's moves)
        feats.update({CameraKeys(cam).pose: dict(pose) for cam in cameras})
    return feats


def frame_dict(
    env: GstvlaFetchEnv,
    obs: dict,
    action: np.ndarray,
    phase: int,
    seed: int,
    segmentation: bool,
    n_objects: int,
):
    """One dataset frame: the observation before ``action``, the action, and the ground truth (object
    arrays padded to ``n_objects`` rows)."""
    s = env.sim_state()
    frame = {}
    for cam in env.cameras:
        keys = CameraKeys(cam)
        frame[keys.image] = obs["pixels"][cam]
        frame[keys.depth] = depth_as_recorded(obs[f"depth.{cam}"].transpose(1, 2, 0))  # (H, W, 1) uint16 mm
        frame[keys.intrinsics] = obs[f"intrinsics.{cam}"]
    frame |= {
        OBS_STATE: obs["agent_pos"],
        ACTION: action.astype(np.float32),
        SIM_EE_POSE: np.concatenate([s["ee_pos"], s["ee_quat"]]).astype(np.float32),
        **{CameraKeys(cam).extrinsics: env.world_from_camera(cam).astype(np.float32) for cam in env.cameras},
        SIM_TARGET_OBJECT: np.array([s["target_object"]], dtype=np.int64),
        SIM_GOAL: s["goal"].astype(np.float32),
        SIM_GRIPPER_OPEN: np.array([s["gripper_width"] / MAX_GRIPPER_WIDTH], dtype=np.float32),
        SIM_EXPERT_PHASE: np.array([phase], dtype=np.int64),
        SIM_SEED: np.array([seed], dtype=np.int64),
        "task": env.task_description,
    }
    if n_objects > 0:
        k = env.scene.n_objects
        poses, half = np.zeros((n_objects, 7), np.float32), np.zeros((n_objects, 3), np.float32)
        if k:
            poses[:k], half[:k] = s["object_poses"], s["object_half_extents"]
        frame[SIM_OBJECT_POSES], frame[SIM_OBJECT_HALF_EXTENTS] = poses, half
        frame[SIM_OBJECT_VALID] = np.arange(n_objects) < k
    if segmentation:
        for cam in env.cameras:
            frame[CameraKeys(cam).segmentation] = env.render_segmentation(cam).astype(np.uint8)
    if len(env.cameras) > 1:
        for cam in env.cameras:
            frame[CameraKeys(cam).pose] = obs[f"extrinsics.{cam}"]
    return frame


def _settings(cfg: RecordConfig) -> dict:
    """The settings a resumed run must share with the run that created the dataset."""
    env = asdict(cfg.env)
    env.pop("features", None)
    env.pop("features_map", None)
    if env.get("state_velocity", False):  # the default: datasets recorded before the flag existed resume
        env.pop("state_velocity")
    if env.get("cameras") == [CAMERA]:  # the default, likewise
        env.pop("cameras")
    if env.get("goal_marker_radius") == GOAL_MARKER_RADIUS:  # the default, likewise
        env.pop("goal_marker_radius")
    return {
        "env_type": cfg.env.type,
        "env": env,
        "seed": cfg.seed,
        "keep_failed": cfg.keep_failed,
        "segmentation": cfg.segmentation,
        "video": cfg.dataset.video,
        "hold_steps": cfg.hold_steps,
        "action_noise": cfg.action_noise,
        # only when set (also for the policy), so datasets recorded before the flags existed still resume
        **(
            {
                "policy": str(cfg.policy.pretrained_path),
                "expert_fraction": cfg.expert_fraction,
                "recovery_steps": cfg.recovery_steps,
            }
            if cfg.policy
            else {}
        ),
        # only when set, so datasets recorded before the flag existed still resume
        **({"task_weights": cfg.task_weights} if cfg.task_weights else {}),
    }


def task_cycle(tasks: list[str], weights: dict[str, int]) -> list[int]:
    """Indices into ``tasks`` of one recording cycle: each task ``weights.get(task, 1)`` times, in order."""
    return [i for i, t in enumerate(tasks) for _ in range(weights.get(t, 1))]


def _open_dataset(
    cfg: RecordConfig, features: dict, root: Path | None, fps: int, robot_type: str
) -> EpisodeWriter:
    """Create the dataset, or resume it (the settings must match); the writer's entries are the kept seeds."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.constants import HF_LEROBOT_HOME

    def create(root: Path):
        return LeRobotDataset.create(
            cfg.dataset.repo_id,
            fps,
            features,
            root=root,
            robot_type=robot_type,
            use_videos=cfg.dataset.video,
            image_writer_threads=cfg.dataset.image_writer_threads,
        )

    writer = EpisodeWriter.open(
        Path(root) if root else HF_LEROBOT_HOME / cfg.dataset.repo_id,
        cfg.dataset.repo_id,
        PROGRESS_FILE,
        _settings(cfg),
        create,
        tool="gstvla-record",
        extra={"tried_seeds": []},
        commit_every=cfg.commit_every,
        image_writer_threads=cfg.dataset.image_writer_threads,
    )
    tried = writer.progress["tried_seeds"]
    tried += [seed for seed in writer.episodes if seed not in tried]  # killed before the attempt was noted
    if writer.lost:  # killed with episodes in memory: try again from the first of them, in seed order
        del tried[tried.index(min(writer.lost)) :]
        writer.save_progress()
    return writer


def run_episode(
    env: GstvlaFetchEnv,
    task: str,
    seed: int,
    segmentation: bool,
    stop: StopRequest,
    n_objects: int,
    hold_steps: int = 0,
    action_noise: float = 0.0,
    driver: PolicyDriver | None = None,
    expert_fraction: float = 0.0,
    recovery_steps: int = 0,
):
    """Roll out from ``reset(seed)``; returns (frames, success) or (None, False) if stopped.

    Each frame records the expert's action. The env executes it plus ``action_noise`` on the displacement,
    or, with a ``driver``, the driver's action (the expert's on a share ``expert_fraction`` of the steps).
    With ``recovery_steps`` the driver acts alone and unrecorded for the first 1..recovery_steps steps,
    then the expert; an episode that ends before the hand-over gives ([], False). After the first success
    ``hold_steps`` more frames are recorded (the env's termination is ignored for them), unless the
    episode's time limit comes first."""
    expert = make_expert(task)
    rng = np.random.default_rng(seed)
    handover = int(rng.integers(1, recovery_steps + 1)) if driver is not None and recovery_steps else 0
    obs, _ = env.reset(seed=seed)
    if driver is not None:
        driver.reset()
    frames, succeeded_at = [], None
    for step in range(env._max_episode_steps):
        if stop.requested:
            return None, False
        # the expert acts before the hand-over too (its action unused), so its phase follows the scene
        action = expert.act(env.sim_state())
        if step < handover:  # the policy acts; nothing is recorded
            obs, _, terminated, truncated, _ = env.step(driver.act(obs, env.task_description))
            if terminated or truncated:
                return [], False
            continue
        frames.append(frame_dict(env, obs, action, expert.phase, seed, segmentation, n_objects))
        executed = action.copy()
        if driver is not None and not handover:
            policy_action = driver.act(obs, env.task_description)  # every step: the queue keeps its timing
            if rng.random() >= expert_fraction:
                executed = policy_action
        if action_noise > 0:
            executed[:3] = np.clip(executed[:3] + rng.normal(0.0, action_noise, 3), -1.0, 1.0)
        obs, _, terminated, truncated, info = env.step(executed)
        if succeeded_at is None and terminated:
            succeeded_at = step
        if succeeded_at is not None and step - succeeded_at >= hold_steps:
            return frames, True
        if truncated:
            return frames, succeeded_at is not None
    return frames, succeeded_at is not None


@parser.wrap()
def record(cfg: RecordConfig) -> Path:
    """Record until the dataset holds ``cfg.episodes`` episodes; returns the dataset root."""
    if isinstance(cfg.env, GstvlaMetaworldEnvConfig):
        from lerobot_gstvla.envs.metaworld import GstvlaMetaworldEnv
        from lerobot_gstvla.scripts import record_metaworld

        unsupported = {
            "--policy.path": cfg.policy is not None,
            "--hold_steps": cfg.hold_steps > 0,
            "--action_noise": cfg.action_noise > 0,
        }
        if any(unsupported.values()):
            raise ValueError(
                f"--env.type=gstvla_metaworld records Meta-World's scripted policies as they act: drop "
                f"{[k for k, v in unsupported.items() if v]}"
            )
        tasks = list(cfg.env.tasks)
        envs = [GstvlaMetaworldEnv(t, **cfg.env.gym_kwargs) for t in tasks]

        def episode(i: int, seed: int, stop: StopRequest):
            return record_metaworld.run_episode(envs[i], seed, stop)

        features = record_metaworld.dataset_features(envs[0], cfg.dataset.video)
        fps, robot_type = cfg.env.fps, record_metaworld.ROBOT_TYPE
    elif isinstance(cfg.env, GstvlaFetchEnvConfig):
        if cfg.env.obs_type != "pixels_depth_agent_pos":
            raise ValueError("--env.obs_type must be pixels_depth_agent_pos to record images and depth")
        tasks = list(cfg.env.tasks)
        envs = [GstvlaFetchEnv(t, **cfg.env.gym_kwargs) for t in tasks]
        n_objects = max(e.scene.n_objects for e in envs)
        driver = PolicyDriver(cfg.policy, cfg.env) if cfg.policy is not None else None

        def episode(i: int, seed: int, stop: StopRequest):
            return run_episode(
                envs[i],
                tasks[i],
                seed,
                cfg.segmentation,
                stop,
                n_objects,
                cfg.hold_steps,
                cfg.action_noise,
                driver,
                cfg.expert_fraction,
                cfg.recovery_steps,
            )

        features = dataset_features(envs, cfg.segmentation, cfg.dataset.video)
        fps, robot_type = FPS, "fetch"
    else:
        raise ValueError(
            f"--env.type={cfg.env.type}: gstvla-record has scripted experts for --env.type=gstvla_fetch and "
            "--env.type=gstvla_metaworld"
        )
    cycle = task_cycle(tasks, cfg.task_weights)
    try:
        writer = _open_dataset(cfg, features, cfg.dataset.root, fps, robot_type)
        root = Path(writer.ds.root)
        max_attempts = cfg.max_attempts or 2 * cfg.episodes + 10
        kept, tried = writer.episodes, writer.progress["tried_seeds"]
        bar = tqdm(
            total=cfg.episodes,
            initial=min(len(writer.entries), cfg.episodes),
            desc=f"recording {','.join(tasks)}",
            unit="ep",
        )
        n_frames, t0 = 0, time.perf_counter()
        with StopRequest() as stop:
            try:
                while len(writer.entries) < cfg.episodes and len(tried) < max_attempts and not stop.requested:
                    seed = cfg.seed + len(tried)
                    i = cycle[len(writer.entries) % len(cycle)]  # kept episodes cycle through the tasks
                    frames, success = episode(i, seed, stop)
                    if frames is None:
                        break  # stopped mid-episode: nothing of it was written
                    # shorter episodes are not kept: [] when the policy ended the episode before the
                    # hand-over, and LeRobot cannot aggregate the statistics of a 1-frame episode
                    if len(frames) >= MIN_EPISODE_FRAMES and (success or cfg.keep_failed):
                        writer.write_episode(frames, seed)
                        bar.update(1)
                        n_frames += len(frames)
                    tried.append(seed)
                    writer.save_progress()
                    bar.set_postfix(
                        tried=len(tried),
                        success=f"{len(writer.entries)}/{len(tried)}",
                        fps=f"{n_frames / (time.perf_counter() - t0):.1f}",
                    )
            finally:
                bar.close()
                writer.close()
        if stop.requested:
            logging.warning(
                "stopped by signal with %d/%d episodes in %s; rerun the same command to resume",
                len(kept),
                cfg.episodes,
                root,
            )
            raise SystemExit(130)
        failed = len(tried) - len(kept)
        if failed and not cfg.keep_failed:
            logging.info("%d of %d episodes the expert did not finish were not kept", failed, len(tried))
        if len(kept) < cfg.episodes:
            raise RuntimeError(
                f"only {len(kept)} successful episodes in {len(tried)} attempts (--max_attempts); "
                f"the dataset in {root} is valid and can be resumed"
            )
        logging.info(
            "recorded %d frames in %.1f s (%.1f frames/s) into %s",
            n_frames,
            time.perf_counter() - t0,
            n_frames / max(time.perf_counter() - t0, 1e-9),
            root,
        )
        return root
    finally:
        for env in envs:
            env.close()


def main():
    from lerobot.utils.utils import init_logging

    init_logging()
    record()


if __name__ == "__main__":
    main()
