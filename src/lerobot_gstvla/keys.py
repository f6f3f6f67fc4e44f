"""The data contract: every key GST-VLA reads from or writes to a dataset, a batch or an env observation.

docs/design.md (Data contract) describes them; this module is the only place that spells them. Per
camera ``<cam>``:

- ``observation.images.<cam>``: RGB (3, H, W), LeRobot's image key;
- ``observation.images.<cam>_depth``: z-depth (1, H, W) aligned to ``<cam>``, LeRobot's depth-camera key
  (a depth-map feature, ``info.is_depth_map``), in the unit LeRobot decodes it to (mm by default, m
  with ``--dataset.depth_output_unit=m``; envs give metres); 0 and LeRobot's decoded invalid return
  (about 0.01 m) are invalid;
- ``observation.intrinsics.<cam>``: pinhole K (3, 3) in pixels of the image as stored, per frame (the
  simulated recordings); a real dataset holds K once per camera in its RGB feature's ``info``
  (``camera.intrinsics``, written by ``gstvla-intrinsics``);
- ``observation.extrinsics.<cam>``: the camera's pose ``world_from_camera`` (4, 4), OpenCV axes, metres,
  per frame (a wrist camera moves with the arm); with several cameras the policy expresses every
  camera's Gaussians in the first camera's frame from these (docs/method.md §9);
- ``sim.segmentation.<cam>``: instance ids of a simulated recording (0 background, i + 1 object i),
  read only by the annotator.

The DA-CoT targets (``observation.dacot`` and its validity mask) are written by ``gstvla-annotate`` and
read only in training; the text processor writes their tokens under ``observation.dacot.*``.
``frame.action_is_pad`` marks the depth-only scene frames of a stage-1 dataset (``gstvla-mix-rgbd``).
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

# LeRobot names a depth camera's stream "<cam>_depth" (its robots' DepthCamera protocol), so its feature
# is observation.images.<cam>_depth; any single-channel visual feature is a depth map.
DEPTH_SUFFIX = "_depth"
# A depth camera's frame packed into a three-channel uint8 image (depth.pack_depth), the form in which it
# crosses LeRobot's remote inference: observation.images.<cam>_depth_packed (robot.PackedDepthRobot).
DEPTH_PACKED_SUFFIX = "_depth_packed"
# Depth as a plain tensor feature: how the simulated envs pass it through LeRobot's simulator layer (which
# types every observation.images.* as uint8 RGB), and GST-VLA datasets' former depth key. The env
# processor (envs.configs.RGBDFeaturesStep) and the policy's camera step rename it to CameraKeys.depth.
OBS_DEPTH_TENSOR = "observation.depth"
OBS_INTRINSICS = "observation.intrinsics"
OBS_EXTRINSICS = "observation.extrinsics"
# Fields of a feature's info in meta/info.json (gstvla-intrinsics): K of the RGB camera as stored, where
# it came from, and the depth sensor's metres per raw unit where it is not LeRobot's assumed 1 mm.
INFO_INTRINSICS = "camera.intrinsics"
INFO_INTRINSICS_SOURCE = "camera.intrinsics_source"
INFO_DEPTH_SCALE = "camera.depth_scale"
# Simulator ground truth written by gstvla-record (world frame, metres; poses [x, y, z, qw, qx, qy, qz]).
SIM_SEGMENTATION = "sim.segmentation"  # per camera; its feature's info["labels"] names ids 1..n per task
SIM_CAMERA_EXTRINSICS = "sim.camera_extrinsics"  # per camera: world_from_camera (4, 4), OpenCV axes
SIM_EE_POSE = "sim.ee_pose"
SIM_GOAL = "sim.goal"
SIM_GRIPPER_OPEN = "sim.gripper_open"
SIM_TARGET_OBJECT = "sim.target_object"
SIM_EXPERT_PHASE = "sim.expert_phase"
SIM_SEED = "sim.seed"
SIM_OBJECT_POSES = "sim.object_poses"
SIM_OBJECT_HALF_EXTENTS = "sim.object_half_extents"
SIM_OBJECT_VALID = "sim.object_valid"
OBS_DACOT = "observation.dacot"
OBS_DACOT_VALID = "observation.dacot_valid"
OBS_DACOT_TOKENS = f"{OBS_DACOT}.tokens"
OBS_DACOT_MASK = f"{OBS_DACOT}.attention_mask"
# A frame without an action target (a depth-only scene of gstvla-mix-rgbd): its whole action chunk is
# padding. The "_is_pad" in the name is what carries it through LeRobot's processors to the policy.
FRAME_ACTION_IS_PAD = "frame.action_is_pad"
# Inputs that are mean/std-normalised (docs/design.md, Data contract): only the state is.
NORMALIZED_OBSERVATION_KEYS = (OBS_STATE,)
# Dataset features that only training reads (DA-CoT targets): never input features of a saved policy,
# so lerobot-eval does not look for them in a simulator.
TRAINING_ONLY_KEYS = (OBS_DACOT, OBS_DACOT_VALID)

__all__ = [
    "ACTION",
    "DEPTH_PACKED_SUFFIX",
    "DEPTH_SUFFIX",
    "FRAME_ACTION_IS_PAD",
    "INFO_DEPTH_SCALE",
    "INFO_INTRINSICS",
    "INFO_INTRINSICS_SOURCE",
    "NORMALIZED_OBSERVATION_KEYS",
    "OBS_DEPTH_TENSOR",
    "OBS_DACOT",
    "OBS_DACOT_MASK",
    "OBS_DACOT_TOKENS",
    "OBS_DACOT_VALID",
    "OBS_IMAGES",
    "OBS_EXTRINSICS",
    "OBS_INTRINSICS",
    "OBS_STATE",
    "SIM_CAMERA_EXTRINSICS",
    "SIM_EE_POSE",
    "SIM_EXPERT_PHASE",
    "SIM_GOAL",
    "SIM_GRIPPER_OPEN",
    "SIM_OBJECT_HALF_EXTENTS",
    "SIM_OBJECT_POSES",
    "SIM_OBJECT_VALID",
    "SIM_SEED",
    "SIM_SEGMENTATION",
    "SIM_TARGET_OBJECT",
    "TRAINING_ONLY_KEYS",
    "CameraKeys",
]


@dataclass(frozen=True)
class CameraKeys:
    """The keys of one camera: ``CameraKeys("front").depth == "observation.images.front_depth"``."""

    camera: str

    @property
    def image(self) -> str:
        return f"{OBS_IMAGES}.{self.camera}"

    @property
    def depth(self) -> str:
        return f"{OBS_IMAGES}.{self.camera}{DEPTH_SUFFIX}"

    @property
    def depth_packed(self) -> str:
        """The depth frame as a packed RGB image (remote inference)."""
        return f"{OBS_IMAGES}.{self.camera}{DEPTH_PACKED_SUFFIX}"

    @property
    def depth_tensor(self) -> str:
        return f"{OBS_DEPTH_TENSOR}.{self.camera}"

    @property
    def intrinsics(self) -> str:
        return f"{OBS_INTRINSICS}.{self.camera}"

    @property
    def pose(self) -> str:
        """The camera's world_from_camera (4, 4) per frame, an observation (a wrist camera's moves)."""
        return f"{OBS_EXTRINSICS}.{self.camera}"

    @property
    def segmentation(self) -> str:
        return f"{SIM_SEGMENTATION}.{self.camera}"

    @property
    def extrinsics(self) -> str:
        return f"{SIM_CAMERA_EXTRINSICS}.{self.camera}"

    @staticmethod
    def camera_of(key: str) -> str:
        """The camera name of a per-camera key: ``camera_of("observation.images.front_depth") == "front"``,
        ``camera_of("observation.intrinsics.front") == "front"``."""
        if key.startswith(f"{OBS_IMAGES}."):
            key = key.removesuffix(DEPTH_PACKED_SUFFIX).removesuffix(DEPTH_SUFFIX)
        return key.rsplit(".", 1)[-1]

    @staticmethod
    def is_packed_depth(key: str) -> bool:
        """Whether ``key`` is a depth camera's frame packed into an RGB image."""
        return key.startswith(f"{OBS_IMAGES}.") and key.endswith(DEPTH_PACKED_SUFFIX)

    @staticmethod
    def is_depth(key: str) -> bool:
        """Whether ``key`` is a depth camera's key, LeRobot's or the plain-tensor one."""
        return (key.startswith(f"{OBS_IMAGES}.") and key.endswith(DEPTH_SUFFIX)) or key.startswith(
            f"{OBS_DEPTH_TENSOR}."
        )
