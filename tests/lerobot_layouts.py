"""Small datasets in the exact layouts users have, written with LeRobot's own functions
(``hw_to_dataset_features``, ``LeRobotDataset.create``, ``add_frame``):

- :func:`so101_realsense_dataset`: what ``lerobot-record`` writes for an SO-101 follower whose camera
  ``front`` is a RealSense with ``use_depth: true``: joints ``<motor>.pos`` (6), ``front`` RGB and
  ``front_depth`` raw uint16 millimetres (0 = no return), both videos by default, no intrinsics.
- :func:`libero_dataset`: the layout of LeRobot's LIBERO datasets (``lerobot/libero``): two RGB cameras
  ``image`` (agentview) and ``wrist_image``, an 8-D state, a 7-D action, no depth, no K.
- :func:`metaworld_mt50_dataset`: the layout of ``lerobot/metaworld_mt50``: one camera ``observation.image``
  (images in the parquet files), a 4-D state and action, the 39-D environment state, no depth, no K.
- :func:`add_end_effector_poses`: what a user adds to a joint-only recording for DA-CoT annotation (the
  end-effector pose and the camera pose, with LeRobot's ``add_features``).

The scene is a table plane with a box at a known pixel and depth, so tests can check geometry by hand.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

SO101_MOTORS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")
TABLE_MM, BOX_MM = 800, 720  # depth of the table plane and of the box top
SO101_FPS, LIBERO_FPS, METAWORLD_FPS = 30, 10, 80


def box_scene(height: int, width: int, t: int, episode: int) -> tuple[np.ndarray, np.ndarray, tuple]:
    """RGB (H, W, 3) uint8, depth (H, W) in mm with a 2-row invalid band at the top, and the box's
    (row, col) slice; the box moves with the episode and the time step."""
    r0, c0 = height // 3 + episode % 3, width // 3 + t % 4 + 2 * (episode % 2)
    box = (slice(r0, r0 + height // 4), slice(c0, c0 + width // 4))
    rgb = np.full((height, width, 3), 90, np.uint8)
    rgb[box] = (200, 40, 40) if episode % 2 == 0 else (40, 40, 200)
    depth = np.full((height, width), TABLE_MM, np.float64)
    depth[box] = BOX_MM
    depth[:2] = 0  # a band without return, as at a sensor's border
    return rgb, depth, box


def so101_recording(
    root: Path,
    episodes: list[list[tuple[np.ndarray, np.ndarray]]],
    video: bool = True,
    repo_id: str = "local/so101_realsense",
):
    """What ``lerobot-record`` writes for an SO-101 follower with a RealSense ``front`` (``use_depth:
    true``), from each episode's frames (RGB uint8 (H, W, 3), raw uint16 depth (H, W)); the joints move
    with the time step."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.feature_utils import hw_to_dataset_features

    height, width = episodes[0][0][0].shape[:2]
    joints = {f"{m}.pos": float for m in SO101_MOTORS}
    cameras = {"front": (height, width, 3), "front_depth": (height, width, 1)}
    features = {
        **hw_to_dataset_features(joints, "action", use_video=video),
        **hw_to_dataset_features({**joints, **cameras}, "observation", use_video=video),
    }
    ds = LeRobotDataset.create(
        repo_id, fps=SO101_FPS, features=features, root=root, robot_type="so101_follower", use_videos=video
    )
    for e, frames in enumerate(episodes):
        for t, (rgb, raw) in enumerate(frames):
            q = np.array([0.1 * t, -0.2 + 0.05 * e, 0.3, 0.0, 0.1, 20.0 - t], np.float32)
            ds.add_frame(
                {
                    "observation.images.front": rgb,
                    "observation.images.front_depth": raw.astype(np.uint16)[..., None],  # (H, W, 1)
                    "observation.state": q,
                    "action": q + np.float32(0.05),
                    "task": "pick up the red cube" if e % 2 == 0 else "pick up the blue cube",
                }
            )
        ds.save_episode()
    ds.finalize()
    return ds


def so101_realsense_dataset(
    root: Path,
    episodes: int = 2,
    frames: int = 10,
    height: int = 48,
    width: int = 64,
    video: bool = True,
    repo_id: str = "local/so101_realsense",
    depth_units_per_mm: float = 1.0,
):
    """The SO-101 + RealSense recording (module docstring) of the box scene. ``depth_units_per_mm=10``
    writes the raw counts of a D405, whose unit is 0.1 mm."""

    def frame(t: int, e: int) -> tuple[np.ndarray, np.ndarray]:
        rgb, depth_mm, _ = box_scene(height, width, t, e)
        return rgb, np.round(depth_mm * depth_units_per_mm)

    recording = [[frame(t, e) for t in range(frames)] for e in range(episodes)]
    return so101_recording(root, recording, video=video, repo_id=repo_id)


def libero_dataset(
    root: Path, episodes: int = 2, frames: int = 10, size: int = 32, repo_id: str = "local/libero_layout"
):
    """LeRobot's LIBERO layout (module docstring), at ``size`` px instead of 256."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    names = ["height", "width", "channel"]
    features = {
        "observation.images.image": {"dtype": "video", "shape": (size, size, 3), "names": names},
        "observation.images.wrist_image": {"dtype": "video", "shape": (size, size, 3), "names": names},
        "observation.state": {
            "dtype": "float32",
            "shape": (8,),
            "names": {"motors": [f"m{i}" for i in range(8)]},
        },
        "action": {"dtype": "float32", "shape": (7,), "names": {"motors": [f"a{i}" for i in range(7)]}},
    }
    ds = LeRobotDataset.create(
        repo_id, fps=LIBERO_FPS, features=features, root=root, robot_type="panda", use_videos=True
    )
    for e in range(episodes):
        for t in range(frames):
            rgb, _, _ = box_scene(size, size, t, e)
            ds.add_frame(
                {
                    "observation.images.image": rgb,
                    "observation.images.wrist_image": rgb[::-1].copy(),
                    "observation.state": np.full(8, 0.01 * t, np.float32),
                    "action": np.array([0.1, 0, -0.1, 0, 0, 0, 1.0 if t < 5 else -1.0], np.float32),
                    "task": "put the bowl on the plate",
                }
            )
        ds.save_episode()
    ds.finalize()
    return ds


# The end-effector path written by add_end_effector_poses, per frame of an episode (metres, downwards in
# the robot base frame): it slows to a dip at frame 4 (pre-grasp), halts at frames 7-8 (grasp) and lifts
# on; the DA-CoT annotator's waypoints are then frames 4, 7 and the last one, 9.
EE_DESCENT_M = (0.0, 0.01, 0.02, 0.03, 0.031, 0.041, 0.051, 0.051, 0.051, 0.061)
# world_from_camera (4, 4) of a camera 0.8 m above the base plane looking straight down (OpenCV axes:
# camera x = base x, camera y = -base y, camera z = -base z).
DOWN_LOOKING_CAMERA = (
    (1.0, 0.0, 0.0, 0.2),
    (0.0, -1.0, 0.0, 0.0),
    (0.0, 0.0, -1.0, 0.8),
    (0.0, 0.0, 0.0, 1.0),
)


def add_end_effector_poses(
    src: Path, dst: Path, repo_id: str = "local/so101_realsense", camera: str = "front"
):
    """What a user adds to a joint-only recording before DA-CoT annotation, with LeRobot's ``add_features``:
    ``demo.ee_pose`` [x, y, z, qw, qx, qy, qz] in the robot base frame (on a real arm: forward kinematics
    of the joints, LeRobot's ``RobotKinematics``) and ``demo.camera_extrinsics.<camera>`` base_from_camera
    (4, 4) (a hand-eye calibration). Here the path is :data:`EE_DESCENT_M` (frames 10 and on repeat its
    last point) at a fixed orientation, the camera :data:`DOWN_LOOKING_CAMERA`. The keys are outside
    ``observation.*``, so no policy takes them as an input a robot would have to give."""
    from lerobot.datasets.dataset_tools import add_features
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=src)
    episode = np.asarray(ds.hf_dataset["episode_index"]).reshape(-1)
    frame = np.asarray(ds.hf_dataset["frame_index"]).reshape(-1)
    descent = np.asarray(EE_DESCENT_M)[np.minimum(frame, len(EE_DESCENT_M) - 1)]
    pose = np.zeros((len(frame), 7), np.float32)
    pose[:, 0], pose[:, 1], pose[:, 2], pose[:, 3] = 0.2 + 0.01 * episode, 0.05, 0.2 - descent, 1.0
    extrinsics = np.broadcast_to(np.asarray(DOWN_LOOKING_CAMERA, np.float32), (len(frame), 4, 4)).copy()
    names = ["x", "y", "z", "qw", "qx", "qy", "qz"]
    return add_features(
        ds,
        {
            "demo.ee_pose": (pose, {"dtype": "float32", "shape": (7,), "names": names}),
            f"demo.camera_extrinsics.{camera}": (
                extrinsics,
                {"dtype": "float32", "shape": (4, 4), "names": None},
            ),
        },
        output_dir=dst,
        repo_id=repo_id,
    )


def wrist_pose(t: int) -> np.ndarray:
    """world_from_camera of the wrist camera of :func:`two_camera_rgbd_dataset` at frame ``t``: it looks
    down like the front camera, 0.3 m lower, and moves 1 cm along world x per frame."""
    T = np.array(DOWN_LOOKING_CAMERA, np.float32)
    T[0, 3] += 0.01 * t
    T[2, 3] -= 0.3
    return T


def two_camera_rgbd_dataset(
    root: Path,
    episodes: int = 2,
    frames: int = 8,
    height: int = 48,
    width: int = 64,
    poses: bool = True,
    repo_id: str = "local/so101_two_realsense",
):
    """What ``lerobot-record`` writes for an SO-101 follower with two RealSense cameras with depth,
    ``front`` and ``wrist`` (SO-101's usual pair): joints, ``<cam>`` RGB and ``<cam>_depth`` raw uint16 mm
    (videos), no intrinsics; with ``poses``, each camera's per-frame world_from_camera as
    ``observation.extrinsics.<cam>`` (added next to the robot's features: the fixed front camera's
    calibration, the wrist camera's from forward kinematics), the front one :data:`DOWN_LOOKING_CAMERA`
    and the wrist one :func:`wrist_pose`."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.feature_utils import hw_to_dataset_features

    joints = {f"{m}.pos": float for m in SO101_MOTORS}
    cameras = {
        "front": (height, width, 3),
        "front_depth": (height, width, 1),
        "wrist": (height, width, 3),
        "wrist_depth": (height, width, 1),
    }
    features = {
        **hw_to_dataset_features(joints, "action"),
        **hw_to_dataset_features({**joints, **cameras}, "observation"),
    }
    if poses:
        for cam in ("front", "wrist"):
            features[f"observation.extrinsics.{cam}"] = {"dtype": "float32", "shape": (4, 4), "names": None}
    ds = LeRobotDataset.create(
        repo_id, fps=SO101_FPS, features=features, root=root, robot_type="so101_follower", use_videos=True
    )
    for e in range(episodes):
        for t in range(frames):
            rgb, depth_mm, _ = box_scene(height, width, t, e)
            wrist_rgb, wrist_mm, _ = box_scene(height, width, t + 2, e + 1)
            q = np.array([0.1 * t, -0.2 + 0.05 * e, 0.3, 0.0, 0.1, 20.0 - t], np.float32)
            frame = {
                "observation.images.front": rgb,
                "observation.images.front_depth": depth_mm.astype(np.uint16)[..., None],
                "observation.images.wrist": wrist_rgb,
                "observation.images.wrist_depth": (wrist_mm - 300).clip(0).astype(np.uint16)[..., None],
                "observation.state": q,
                "action": q + np.float32(0.05),
                "task": "pick up the red cube" if e % 2 == 0 else "pick up the blue cube",
            }
            if poses:
                frame["observation.extrinsics.front"] = np.array(DOWN_LOOKING_CAMERA, np.float32)
                frame["observation.extrinsics.wrist"] = wrist_pose(t)
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return ds


def metaworld_mt50_dataset(root: Path, episodes: int = 2, frames: int = 12, size: int = 48):
    """The layout of LeRobot's ``lerobot/metaworld_mt50`` (its card): one camera ``observation.image``
    (480 x 480 images in the parquet files, here ``size``), a 4-D state (hand xyz, gripper opening), a 4-D
    action, Meta-World's 39-D observation as ``observation.environment_state``, ``next.reward``,
    ``next.success``, 80 fps, no depth, no K."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.image": {
            "dtype": "image",
            "shape": (size, size, 3),
            "names": ["height", "width", "channel"],
        },
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (39,), "names": None},
        "action": {"dtype": "float32", "shape": (4,), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    }
    ds = LeRobotDataset.create(
        "lerobot/metaworld_mt50",
        fps=METAWORLD_FPS,
        features=features,
        root=root,
        robot_type="sawyer",
        use_videos=False,
    )
    for e in range(episodes):
        for t in range(frames):
            rgb, _, _ = box_scene(size, size, t, e)
            hand = np.array([0.0, 0.6 + 0.01 * t, 0.2, 1.0], np.float32)
            ds.add_frame(
                {
                    "observation.image": rgb,
                    "observation.state": hand,
                    "observation.environment_state": np.concatenate([hand, np.zeros(35, np.float32)]),
                    "action": np.array([0.0, 1.0, 0.0, -1.0], np.float32),
                    "next.reward": np.array([0.1 * t], np.float32),
                    "next.success": np.array([t == frames - 1]),
                    "task": "Push the puck to a goal",
                }
            )
        ds.save_episode()
    ds.finalize()
    return ds
