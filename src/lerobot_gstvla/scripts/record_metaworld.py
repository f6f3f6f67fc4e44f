"""What ``gstvla-record --env.type=gstvla_metaworld`` adds to the recorder: Meta-World's own scripted
policies as the experts, and the frame layout of a Meta-World recording.

Every frame holds LeRobot's Meta-World observation (``observation.images.corner2`` RGB,
``observation.state`` 4-D) plus corner2's depth as LeRobot records a depth camera
(``observation.images.corner2_depth``, uint16 mm, 0 = invalid) and its K (``observation.intrinsics.corner2``),
the expert's action (clipped to [-1, 1] as the env clips it), the task description as the task, and the
simulator's ground truth the state annotator reads (``gstvla-annotate --locator=state``):
``sim.ee_pose`` (the tool centre between the fingers and the hand's quaternion), ``sim.object_poses``
(1, 7) (the task's first object), ``sim.goal``, ``sim.gripper_open`` (LeRobot's opening in [0, 1]),
``sim.target_object`` (0; -1 for reach, whose instruction names only a place) and
``sim.camera_extrinsics.corner2``. An episode ends at the expert's success (kept) or at the step limit
(dropped unless ``--keep_failed=true``).
"""

from __future__ import annotations

import numpy as np

from lerobot_gstvla.data.depth import depth_as_recorded
from lerobot_gstvla.data.writer import camera_features
from lerobot_gstvla.envs.metaworld import GstvlaMetaworldEnv
from lerobot_gstvla.keys import (
    ACTION,
    OBS_STATE,
    SIM_EE_POSE,
    SIM_GOAL,
    SIM_GRIPPER_OPEN,
    SIM_OBJECT_POSES,
    SIM_OBJECT_VALID,
    SIM_SEED,
    SIM_TARGET_OBJECT,
    CameraKeys,
)

STATE_NAMES = ["eef.x", "eef.y", "eef.z", "gripper.opening"]  # LeRobot's Meta-World names
ACTION_NAMES = ["eef.delta.x", "eef.delta.y", "eef.delta.z", "gripper.command"]
ROBOT_TYPE = "sawyer"


def dataset_features(env: GstvlaMetaworldEnv, video: bool) -> dict:
    """LeRobot feature spec of a Meta-World recording."""
    pose = {"dtype": "float32", "shape": (4, 4), "names": None}
    return {
        **camera_features(env.camera, env.height, env.width, video),
        OBS_STATE: {"dtype": "float32", "shape": (4,), "names": STATE_NAMES},
        ACTION: {"dtype": "float32", "shape": (4,), "names": ACTION_NAMES},
        SIM_EE_POSE: {"dtype": "float32", "shape": (7,), "names": ["x", "y", "z", "qw", "qx", "qy", "qz"]},
        CameraKeys(env.camera).extrinsics: pose,
        SIM_OBJECT_POSES: {"dtype": "float32", "shape": (1, 7), "names": None},
        SIM_OBJECT_VALID: {"dtype": "bool", "shape": (1,), "names": None},
        SIM_TARGET_OBJECT: {"dtype": "int64", "shape": (1,), "names": None},
        SIM_GOAL: {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
        SIM_GRIPPER_OPEN: {"dtype": "float32", "shape": (1,), "names": None},
        SIM_SEED: {"dtype": "int64", "shape": (1,), "names": None},
    }


def frame_dict(env: GstvlaMetaworldEnv, obs: dict, action: np.ndarray, seed: int) -> dict:
    """One dataset frame: the observation before ``action``, the action and the ground truth."""
    s = env.sim_state()
    keys = CameraKeys(env.camera)
    return {
        keys.image: obs["pixels"][env.camera],
        keys.depth: depth_as_recorded(obs[f"depth.{env.camera}"].transpose(1, 2, 0)),  # (H, W, 1) uint16 mm
        keys.intrinsics: obs[f"intrinsics.{env.camera}"],
        OBS_STATE: np.asarray(obs["agent_pos"], dtype=np.float32),
        ACTION: action.astype(np.float32),
        SIM_EE_POSE: np.concatenate([s["tcp_pos"], s["ee_quat"]]).astype(np.float32),
        keys.extrinsics: s["world_from_camera"].astype(np.float32),
        SIM_OBJECT_POSES: np.concatenate([s["object_pos"], s["object_quat"]])[None].astype(np.float32),
        SIM_OBJECT_VALID: np.array([True]),
        SIM_TARGET_OBJECT: np.array([-1 if s["target_is_place"] else 0], dtype=np.int64),
        SIM_GOAL: s["goal"].astype(np.float32),
        SIM_GRIPPER_OPEN: np.array([s["gripper_open"]], dtype=np.float32),
        SIM_SEED: np.array([seed], dtype=np.int64),
        "task": env.task_description,
    }


def run_episode(env: GstvlaMetaworldEnv, seed: int, stop) -> tuple[list | None, bool]:
    """The scripted policy from ``reset(seed)`` until success or the step limit: (frames, success), or
    (None, False) when stopped."""
    obs, _ = env.reset(seed=seed)
    frames = []
    for _ in range(env._max_episode_steps):
        if stop.requested:
            return None, False
        action = env.expert_action()
        frames.append(frame_dict(env, obs, action, seed))
        obs, _, terminated, truncated, info = env.step(action)
        if info["is_success"]:
            return frames, True
        if terminated or truncated:
            break
    return frames, False
