"""Fetch RGB-D tasks: a gymnasium env with RGB, metric depth and exact intrinsics from a fixed camera.

Observation (``obs_type="pixels_depth_agent_pos"``, the LeRobot-facing layout)::

    {"pixels": {"front": (H, W, 3) uint8},
     "agent_pos": (8,) float32,          # STATE_NAMES, camera frame (4 with state_velocity=False)
     "depth.front": (1, H, W) float32,   # z-depth in metres, OpenCV camera; 0 where nothing is hit
     "intrinsics.front": (3, 3) float32} # pinhole K of that image (pixel centres at j + 0.5)

``cameras`` (default ``("front",)``, see :data:`lerobot_gstvla.envs.tasks.CAMERAS`) names the cameras: each
gives ``pixels/<cam>``, ``depth.<cam>`` and ``intrinsics.<cam>``, and with several cameras also
``extrinsics.<cam>`` (4, 4) float32, the camera's world_from_camera (OpenCV axes, metres) at that
frame: ``wrist`` rides on the gripper and moves with it. With one camera the observation is the one above,
exactly. The first camera (a fixed one, ``front``) is the reference frame of the state, and
:meth:`GstvlaFetchEnv.render` returns its RGB.

``obs_type="agent_pos"`` skips rendering (fast, for expert checks). The action is Fetch's native
``(dx, dy, dz, gripper)`` in [-1, 1]: end-effector displacement in the *world* frame, 5 cm per unit,
and +1 opens / -1 closes the fingers. An episode terminates on success and truncates after
``episode_length`` steps. :meth:`GstvlaFetchEnv.sim_state` gives the simulator ground truth.

The state is the end-effector's position and velocity and the finger opening and its rate (STATE_NAMES);
``state_velocity=False`` keeps the positions only (POSITION_STATE_NAMES). A policy cloned from the
scripted experts leans on the motion it observes: it fails from rest and succeeds once moving, and
without the velocities it does no better (docs/experiments.md, "What limits control: the first step").
"""

import gymnasium as gym
import mujoco
import numpy as np

from lerobot_gstvla.data.poses import camera_from_world, world_from_mujoco_camera
from lerobot_gstvla.envs.fetch_scene import MJ_CAMERAS, FetchScene
from lerobot_gstvla.envs.tasks import (
    CUBE_HALF,
    FPS,
    GOAL_MARKER_RADIUS,
    SUCCESS_RADIUS,
    check_cameras,
    task_spec,
)
from lerobot_gstvla.model.geometry import intrinsics_from_fovy

CAMERA = "front"  # the default (and first) camera
POSITION_STATE_NAMES = ("ee_x", "ee_y", "ee_z", "gripper_width")
STATE_NAMES = (
    "ee_x",
    "ee_y",
    "ee_z",
    "ee_vx",
    "ee_vy",
    "ee_vz",
    "gripper_width",
    "gripper_width_vel",
)


def state_names(velocity: bool = True) -> tuple[str, ...]:
    """The names of the policy's state vector: positions, and with ``velocity`` their rates too."""
    return STATE_NAMES if velocity else POSITION_STATE_NAMES


class GstvlaFetchEnv(gym.Env):
    """One Fetch RGB-D task (see the module docstring for observation, action and episode rules)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(
        self,
        task: str = "pick_place",
        obs_type: str = "pixels_depth_agent_pos",
        observation_height: int = 224,
        observation_width: int = 224,
        episode_length: int | None = None,
        render_mode: str = "rgb_array",
        state_velocity: bool = True,
        cameras: tuple[str, ...] | list[str] = (CAMERA,),
        goal_marker_radius: float = GOAL_MARKER_RADIUS,
    ):
        if obs_type not in ("pixels_depth_agent_pos", "agent_pos"):
            raise ValueError(f"obs_type={obs_type!r}; use 'pixels_depth_agent_pos' or 'agent_pos'")
        self.task = task
        self.spec_task = task_spec(task)
        self.obs_type = obs_type
        self.render_mode = render_mode
        self.state_velocity = state_velocity
        self.state_names = state_names(state_velocity)
        self.cameras = check_cameras(cameras)
        self.height, self.width = observation_height, observation_width
        self._max_episode_steps = episode_length or self.spec_task.episode_length
        if not 0 < goal_marker_radius <= SUCCESS_RADIUS:
            raise ValueError(
                f"goal_marker_radius={goal_marker_radius}: draw the goal with a radius in (0, {SUCCESS_RADIUS}] m "
                f"({SUCCESS_RADIUS} is the ball that counts as success)"
            )
        self.scene = FetchScene(
            self.spec_task.scene,
            width=self.width,
            height=self.height,
            wrist_camera="wrist" in self.cameras,
            side_camera="side" in self.cameras,
        )
        if goal_marker_radius != GOAL_MARKER_RADIUS:  # drawn only: is_success keeps its threshold
            self.scene.model.site_size[self.scene.target_site] = goal_marker_radius
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        spaces = {
            "agent_pos": gym.spaces.Box(-np.inf, np.inf, shape=(len(self.state_names),), dtype=np.float32)
        }
        if obs_type == "pixels_depth_agent_pos":
            hw = (self.height, self.width)
            spaces["pixels"] = gym.spaces.Dict(
                {cam: gym.spaces.Box(0, 255, shape=(*hw, 3), dtype=np.uint8) for cam in self.cameras}
            )
            for cam in self.cameras:
                spaces[f"depth.{cam}"] = gym.spaces.Box(0.0, np.inf, shape=(1, *hw), dtype=np.float32)
                spaces[f"intrinsics.{cam}"] = gym.spaces.Box(-np.inf, np.inf, shape=(3, 3), dtype=np.float32)
                if len(self.cameras) > 1:
                    spaces[f"extrinsics.{cam}"] = gym.spaces.Box(
                        -np.inf, np.inf, shape=(4, 4), dtype=np.float32
                    )
        self.observation_space = gym.spaces.Dict(spaces)
        # K of each camera; ``intrinsics`` is the first camera's
        self.camera_intrinsics = {
            cam: intrinsics_from_fovy(
                self.scene.camera_fovy(MJ_CAMERAS[cam]), self.height, self.width
            ).numpy()
            for cam in self.cameras
        }
        self.intrinsics = self.camera_intrinsics[self.cameras[0]]
        self.task_description = self._instruction()
        self._renderer = None  # created on first use: the GL context must live in the process that renders
        self._frame = None
        self._steps = 0

    # --- gym API -------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.scene.reset(seed=seed)
        self.scene.place_target_marker()
        self.task_description = self._instruction()
        self._steps = 0
        return self._observation(), {"is_success": False, "task": self.task_description}

    def step(self, action):
        action = np.asarray(action, dtype=np.float64).reshape(4)
        self.scene.step(action)
        self._steps += 1
        success = self.is_success()
        obs = self._observation()
        truncated = self._steps >= self._max_episode_steps
        return obs, float(success), success, truncated, {"is_success": success, "task": self.task_description}

    def render(self) -> np.ndarray:
        """RGB of the first camera (front) at the current state, (H, W, 3) uint8."""
        if self._frame is None:
            self._frame = self.render_rgbd()[0]
        return self._frame

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.scene.close()

    # --- simulator ground truth ------------------------------------------------------------------
    def is_success(self) -> bool:
        s = self.scene
        point = s.grip_pos() if s.n_objects == 0 else s.object_pos(s.target_object)
        return bool(np.linalg.norm(point - s.goal) < s.distance_threshold)

    def world_from_camera(self, camera: str | None = None) -> np.ndarray:
        """4x4 world_from_camera of ``camera`` (default the first, front), OpenCV axes, at the current
        kinematics (MuJoCo's ``cam_xpos`` / ``cam_xmat``)."""
        return world_from_mujoco_camera(*self.scene.camera_pose(self._mj_camera(camera)))

    def sim_state(self) -> dict:
        """Ground truth in the world frame (metres, quaternions w-first) for experts and the recorder."""
        s = self.scene
        fingers, finger_vel = s.finger_qpos_qvel()
        n = s.n_objects
        return {
            "ee_pos": s.grip_pos(),
            "ee_quat": s.grip_quat(),
            "ee_vel": s.grip_velp(),
            "gripper_width": float(fingers.sum()),
            "gripper_width_vel": float(finger_vel.sum()),
            "object_poses": np.array([s.object_pose(i) for i in range(n)]).reshape(n, 7),
            "object_half_extents": np.full((n, 3), CUBE_HALF),
            "target_object": s.target_object,
            "goal": s.goal.copy(),
            "world_from_camera": self.world_from_camera(),  # the first camera's: the state's frame
        }

    def agent_pos(self, state: dict | None = None) -> np.ndarray:
        """The policy's state vector (``self.state_names``): end-effector position in the camera frame and
        finger opening; with ``state_velocity`` their velocities too."""
        st = state or self.sim_state()
        T = st["world_from_camera"]
        pos = camera_from_world(st["ee_pos"], T)
        if not self.state_velocity:
            return np.concatenate([pos, [st["gripper_width"]]]).astype(np.float32)
        vel = T[:3, :3].T @ st["ee_vel"]
        return np.concatenate([pos, vel, [st["gripper_width"], st["gripper_width_vel"]]]).astype(np.float32)

    # --- rendering -------------------------------------------------------------------------------
    def _ensure_renderer(self):
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.scene.model, self.height, self.width)
            m = self.scene.model
            self._far = float(m.vis.map.zfar * m.stat.extent)
        return self._renderer

    def _mj_camera(self, camera: str | None) -> str:
        """The MuJoCo name of one of this env's cameras (None: the first)."""
        camera = self.cameras[0] if camera is None else camera
        if camera not in self.cameras:
            raise ValueError(f"camera {camera!r} is not one of this env's cameras {list(self.cameras)}")
        return MJ_CAMERAS[camera]

    def render_rgbd(self, camera: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """RGB (H, W, 3) uint8 and z-depth (1, H, W) float32 metres (0 = nothing hit) of ``camera``
        (default the first, front)."""
        r = self._ensure_renderer()
        r.update_scene(self.scene.data, camera=self._mj_camera(camera))
        rgb = r.render().copy()
        r.enable_depth_rendering()
        depth = r.render().astype(np.float32)
        r.disable_depth_rendering()
        depth[~np.isfinite(depth) | (depth >= 0.999 * self._far)] = 0.0
        return rgb, depth[None]

    def _render_ids(self, camera: str | None = None) -> np.ndarray:
        """MuJoCo's segmentation of ``camera`` (default the first): (H, W, 2) of (object id, object type)."""
        r = self._ensure_renderer()
        r.update_scene(self.scene.data, camera=self._mj_camera(camera))
        r.enable_segmentation_rendering()
        seg = r.render()
        r.disable_segmentation_rendering()
        return seg

    def render_segmentation(self, camera: str | None = None) -> np.ndarray:
        """Object ids (H, W) int32 of ``camera`` (default the first): 0 background, i + 1 for cube i."""
        seg = self._render_ids(camera)
        lut = np.zeros(self.scene.model.ngeom + 1, dtype=np.int32)
        for i, gid in enumerate(self.scene.object_geom_ids):
            lut[gid] = i + 1
        is_geom = seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
        return np.where(is_geom, lut[np.clip(seg[..., 0], 0, None)], 0).astype(np.int32)

    def visible_pixels(self, camera: str | None = None) -> dict[str, int]:
        """How many pixels of ``camera`` (default the first, front) show the purple goal marker
        (``"target"``) and the cube the instruction names (``"object"``, 0 for reach, which has none), and
        whether the goal's centre projects inside the image (``"target_in_frame"``, 0 or 1): does the
        scene show where to go."""
        seg = self._render_ids(camera)
        site, geom = int(mujoco.mjtObj.mjOBJ_SITE), int(mujoco.mjtObj.mjOBJ_GEOM)
        target = int(((seg[..., 1] == site) & (seg[..., 0] == self.scene.target_site)).sum())
        obj = 0
        if self.scene.n_objects:
            gid = self.scene.object_geom_ids[self.scene.target_object]
            obj = int(((seg[..., 1] == geom) & (seg[..., 0] == gid)).sum())
        p = camera_from_world(self.scene.goal, self.world_from_camera(camera))
        u, v = (self.camera_intrinsics[camera or self.cameras[0]] @ p)[:2] / p[2]
        in_frame = int(p[2] > 0 and 0 <= u < self.width and 0 <= v < self.height)
        return {"target": target, "object": obj, "target_in_frame": in_frame}

    def segmentation_labels(self) -> dict[str, list[str]]:
        """Instruction -> names of the segmentation ids 1..n (:meth:`render_segmentation`), for every
        instruction this task gives: what the annotator matches the instruction's phrases against."""
        colors = self.spec_task.scene.colors
        labels = [f"{c} cube" for c in colors]
        return {self.spec_task.instruction.format(color=c): labels for c in (colors or ("",))}

    # --- helpers ---------------------------------------------------------------------------------
    def _instruction(self) -> str:
        colors = self.spec_task.scene.colors
        color = colors[self.scene.target_object] if colors else ""
        return self.spec_task.instruction.format(color=color)

    def _observation(self) -> dict:
        state = self.sim_state()
        obs = {"agent_pos": self.agent_pos(state)}
        self._frame = None
        if self.obs_type == "pixels_depth_agent_pos":
            obs["pixels"] = {}
            for cam in self.cameras:
                rgb, depth = self.render_rgbd(cam)
                obs["pixels"][cam] = rgb
                obs[f"depth.{cam}"] = depth
                obs[f"intrinsics.{cam}"] = self.camera_intrinsics[cam].copy()
                if len(self.cameras) > 1:
                    obs[f"extrinsics.{cam}"] = self.world_from_camera(cam).astype(np.float32)
            self._frame = obs["pixels"][self.cameras[0]]
        return obs
