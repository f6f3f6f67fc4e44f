"""Meta-World with depth: LeRobot's own Meta-World env plus corner2's metric depth, K and pose.

:class:`GstvlaMetaworldEnv` subclasses LeRobot's ``MetaworldEnv`` (``lerobot.sim.integrations.metaworld``),
so the task, its seeding (``reset(seed)`` fixes the object and goal positions), the 4-D state and action,
the 500-step limit and success ending the episode are LeRobot's. What it adds, for the camera
``corner2`` as LeRobot places and flips it::

    {"pixels": {"corner2": (H, W, 3) uint8},     # LeRobot's frame (rotated by 180 degrees)
     "agent_pos": (4,) float64,                   # hand xyz (world, m), gripper opening in [0, 1]
     "depth.corner2": (1, H, W) float32,          # z-depth in metres, 0 where nothing is within 10 m
     "intrinsics.corner2": (3, 3) float32}        # pinhole K of that image

Frames are rendered at the size asked for (``observation_height/width``; LeRobot's env always renders
480 x 480). :meth:`world_from_camera` is the
camera's pose (OpenCV axes, for the flipped image) and :meth:`sim_state` the simulator's ground truth that
the recorder stores and the DA-CoT annotator reads (:mod:`lerobot_gstvla.data.annotation.state`).

``render_profile="lerobot"`` renders with Meta-World's own quality settings, so the RGB equals LeRobot's
env's pixel for pixel at 480 x 480 (and a policy trained on ``lerobot/metaworld_mt50`` sees its images);
its depth comes from a second pass without multisampling (a 4-sample depth buffer, resolved, was off by
a median 7 mm and 4.9 cm at the 90th percentile against ray casts at 64 px; this pass by 1e-6 m).
``"fast"`` lowers the shadow map to 1024 and turns multisampling off (``offsamples`` 0), and RGB and depth
come from one pass (Gymnasium's ``rgbd_tuple``): 2.3x faster per frame at 128 px here, with softer
shadows and aliased edges (docs/simulation.md).
"""

from __future__ import annotations

import mujoco
import numpy as np
from lerobot.sim.integrations.metaworld import MetaworldEnv

from lerobot_gstvla.data.poses import mat_to_quat, world_from_mujoco_camera
from lerobot_gstvla.envs.metaworld_tasks import (
    CAMERA,
    CORNER2_FOVY,
    EPISODE_LENGTH,
    RENDER_PROFILES,
)
from lerobot_gstvla.model.geometry import intrinsics_from_fovy

MAX_DEPTH_M = 10.0  # LeRobot's depth codec spans 0.01-10 m; the background (about 80 m) is no return
# the 180-degree rotation of every frame (np.flip(img, (0, 1))): the camera turned about its optical axis
FLIP_180 = np.diag([-1.0, -1.0, 1.0])
REACH_TASKS = ("reach-v3", "reach-wall-v3")  # the instruction names a place, not an object


class GstvlaMetaworldEnv(MetaworldEnv):
    """One Meta-World task with corner2's RGB, depth and K (module docstring)."""

    def __init__(
        self,
        task: str,
        observation_height: int = 480,
        observation_width: int = 480,
        render_profile: str = "lerobot",
        episode_length: int | None = None,
        render_mode: str = "rgb_array",
    ):
        if render_profile not in RENDER_PROFILES:
            raise ValueError(f"render_profile={render_profile!r}; use one of {RENDER_PROFILES}")
        super().__init__(
            task,
            camera_name=CAMERA,
            obs_type="pixels_agent_pos",
            render_mode=render_mode,
            observation_width=observation_width,
            observation_height=observation_height,
        )
        self.render_profile = render_profile
        self._max_episode_steps = min(episode_length or EPISODE_LENGTH, EPISODE_LENGTH)
        self.camera = CAMERA
        self.height, self.width = observation_height, observation_width
        hw = (observation_height, observation_width)
        self.intrinsics = intrinsics_from_fovy(CORNER2_FOVY, *hw).numpy()
        self.observation_space = gym_spaces(hw)
        self.raw_obs: np.ndarray | None = None  # Meta-World's 39-D observation, what its experts read
        self._frame: np.ndarray | None = None

    # --- LeRobot's env, at the size and quality asked for --------------------------------------------
    def _ensure_env(self) -> None:
        if self._env is not None:
            return
        super()._ensure_env()  # LeRobot's construction: MT1(seed=42), corner2 moved, seeded resets
        env = self._env
        vis = env.model.vis
        vis.global_.offwidth = max(vis.global_.offwidth, self.width)
        vis.global_.offheight = max(vis.global_.offheight, self.height)
        self._depth_renderer = None
        if self.render_profile == "fast":  # read when the renderer's context is made: before any render
            vis.quality.shadowsize = 1024
            vis.quality.offsamples = 0
        else:  # depth from a context without multisampling: a resolved 4-sample depth is off at edges
            samples, vis.quality.offsamples = vis.quality.offsamples, 0
            self._depth_renderer = mujoco.Renderer(env.model, self.height, self.width)
            vis.quality.offsamples = samples
        env.width, env.height = self.width, self.height
        env.mujoco_renderer.width, env.mujoco_renderer.height = self.width, self.height
        self._cam_id = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA)
        m = env.model
        self._near = float(m.vis.map.znear * m.stat.extent)
        self._far = float(m.vis.map.zfar * m.stat.extent)

    def render_rgbd(self) -> tuple[np.ndarray, np.ndarray]:
        """corner2's RGB (H, W, 3) uint8 and z-depth (1, H, W) float32 metres (0 = no return within
        MAX_DEPTH_M), both rotated by 180 degrees as LeRobot's frames are (render profiles: module docstring)."""
        self._ensure_env()
        if self._depth_renderer is None:  # one pass: RGB and the z-buffer
            rgb, z = self._env.mujoco_renderer.render("rgbd_tuple")
            depth = self._near / (1.0 - z.astype(np.float64) * (1.0 - self._near / self._far))
        else:  # Meta-World's multisampled RGB, and the depth of a pass without multisampling
            rgb = self._env.mujoco_renderer.render("rgb_array")
            r = self._depth_renderer
            r.update_scene(self._env.data, camera=self._cam_id)
            r.enable_depth_rendering()
            depth = r.render().astype(np.float64)  # metres, upright like gymnasium's image
            r.disable_depth_rendering()
        depth[~np.isfinite(depth) | (depth > MAX_DEPTH_M)] = 0.0
        rgb = np.ascontiguousarray(np.flip(rgb, (0, 1)))
        depth = np.ascontiguousarray(np.flip(depth, (0, 1)), dtype=np.float32)
        return rgb, depth[None]

    def render(self) -> np.ndarray:
        """LeRobot's frame of the current state (the observation's, when one was just made)."""
        if self._frame is None:
            self._frame = self.render_rgbd()[0]
        return self._frame

    def _format_raw_obs(self, raw_obs: np.ndarray) -> dict:
        self.raw_obs = np.asarray(raw_obs, dtype=np.float64)
        rgb, depth = self.render_rgbd()
        self._frame = rgb
        return {
            "pixels": {CAMERA: rgb},
            "agent_pos": self.raw_obs[:4].copy(),
            f"depth.{CAMERA}": depth,
            f"intrinsics.{CAMERA}": self.intrinsics.copy(),
        }

    def close(self):
        if getattr(self, "_depth_renderer", None) is not None:
            self._depth_renderer.close()
            self._depth_renderer = None
        super().close()

    def reset(self, seed: int | None = None, **kwargs):
        obs, info = super().reset(seed=seed, **kwargs)
        return obs, {**info, "task": self.task_description}

    # --- ground truth -----------------------------------------------------------------------------------
    def world_from_camera(self) -> np.ndarray:
        """4x4 world_from_camera of corner2 in OpenCV axes for LeRobot's (flipped) image."""
        self._ensure_env()
        d = self._env.data
        T = world_from_mujoco_camera(d.cam_xpos[self._cam_id], d.cam_xmat[self._cam_id])
        T[:3, :3] = T[:3, :3] @ FLIP_180
        return T

    def expert_action(self) -> np.ndarray:
        """Meta-World's scripted policy (LeRobot's ``expert_policy``) at the last observation, clipped to
        the action space as the env clips it."""
        if self.raw_obs is None:
            raise RuntimeError("expert_action needs an observation: call reset() first")
        return np.clip(self.expert_policy.get_action(self.raw_obs), -1.0, 1.0).astype(np.float32)

    def sim_state(self) -> dict:
        """Ground truth in the world frame (metres, quaternions w-first): the hand (``agent_pos``'s point)
        and its orientation, the tool centre between the fingers, the gripper opening, the task's first
        object and its orientation, the goal, the camera pose."""
        self._ensure_env()
        env = self._env
        goal = np.asarray(env._target_pos, dtype=np.float64).copy()
        return {
            "ee_pos": np.asarray(env.get_endeff_pos(), dtype=np.float64).copy(),
            "ee_quat": mat_to_quat(env.data.body("hand").xmat.reshape(3, 3)),
            "tcp_pos": np.asarray(env.tcp_center, dtype=np.float64).copy(),
            "gripper_open": float(self.raw_obs[3]) if self.raw_obs is not None else float("nan"),
            "object_pos": np.asarray(env._get_pos_objects()[:3], dtype=np.float64).copy(),
            "object_quat": np.asarray(env._get_quat_objects()[:4], dtype=np.float64).copy(),
            "goal": goal,
            "target_is_place": self.task in REACH_TASKS,
            "world_from_camera": self.world_from_camera(),
        }


def gym_spaces(hw: tuple[int, int]):
    import gymnasium as gym

    return gym.spaces.Dict(
        {
            "pixels": gym.spaces.Dict({CAMERA: gym.spaces.Box(0, 255, shape=(*hw, 3), dtype=np.uint8)}),
            "agent_pos": gym.spaces.Box(-1000.0, 1000.0, shape=(4,), dtype=np.float64),
            f"depth.{CAMERA}": gym.spaces.Box(0.0, np.inf, shape=(1, *hw), dtype=np.float32),
            f"intrinsics.{CAMERA}": gym.spaces.Box(-np.inf, np.inf, shape=(3, 3), dtype=np.float32),
        }
    )
