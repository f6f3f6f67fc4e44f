"""The MuJoCo scene of the Fetch RGB-D tasks: gymnasium-robotics' Fetch robot, a table, coloured cubes.

:class:`FetchScene` reuses gymnasium-robotics' Fetch physics (mocap arm control, gripper actuators,
20 substeps of 2 ms per step) and replaces its scene: ``n_objects`` coloured 5 cm cubes placed apart on
the table, a target marker, and which cube the instruction names. Rendering is not done here (see
:mod:`lerobot_gstvla.envs.fetch`).

Cameras (MuJoCo names in :data:`MJ_CAMERAS`): ``front`` is Fetch's fixed ``external_camera_0``; ``wrist``
is a camera this module adds to the gripper body (``robot0:gripper_link``) of a patched copy of
gymnasium-robotics' ``robot.xml`` (:func:`robot_xml_path`), only in scenes built with ``wrist_camera=True``:
a scene without it is the one it has always been, file for file. ``side`` is a fixed camera this module
adds to the world (only in scenes built with ``side_camera=True``), beside the table opposite the robot's
reach: the arm, which hides the goal from ``front`` in about a fifth of the resets, seldom stands between
it and the goal (docs/experiments.md, "Targets the cameras can see"). A camera has no mass and no
geometry, so physics is the same with or without it.
"""

import hashlib
import os
import re
import tempfile
from pathlib import Path

import gymnasium_robotics
import mujoco
import numpy as np
from gymnasium_robotics.envs.fetch.fetch_env import MujocoFetchEnv

from lerobot_gstvla.envs.tasks import CUBE_HALF, TABLE_TOP_Z, SceneSpec

ASSETS = Path(gymnasium_robotics.__file__).parent / "envs" / "assets"
CAMERA = "external_camera_0"  # the fixed external camera of Fetch's robot.xml, called "front" here
WRIST_CAMERA = "gstvla:wrist_camera"  # the camera added to the gripper, called "wrist" here
SIDE_CAMERA = "gstvla:side_camera"  # the fixed camera added beside the table, called "side" here
# the env's camera names -> MuJoCo camera names
MJ_CAMERAS = {"front": CAMERA, "wrist": WRIST_CAMERA, "side": SIDE_CAMERA}
# The side camera, world frame: 1 m high, 0.9 m to the side of the table's centre line (y = 0.75), looking
# at (1.3, 0.75, 0.5) above the table's centre: image right is world +x, and it looks along (0, 0.9, -0.5).
SIDE_CAMERA_XML = (
    '\n    <camera name="gstvla:side_camera" mode="fixed" pos="1.3 -0.15 1.0" '
    'xyaxes="1 0 0 0 0.485643 0.874157" fovy="45"/>'
)
# The wrist camera in the gripper link's frame. Fetch holds the gripper pointing down: its x axis is the
# world's -z (towards the table), y the world's y (the fingers open along it), z the world's +x (away from
# the robot). The camera sits 8 cm behind the fingers (robot side), level with their tops and just below
# the gripper's housing, and looks down and forward at 45 degrees: the closed finger tips just above the
# image centre (open, at its sides), the cube between them, and the table under the gripper: grasping a
# cube, from 6 cm behind the grip to 24 cm ahead of it, 14 cm across the centre row (32 cm from the start
# height, 20 cm above the table).
WRIST_CAMERA_XML = '<camera name="{name}" mode="fixed" pos="{pos}" xyaxes="{xyaxes}" fovy="{fovy}"/>'
WRIST_CAMERA_POS = (-0.04, 0.0, -0.08)  # metres, gripper frame (the grip site is at (0.02, 0, 0))
WRIST_CAMERA_PITCH = 45.0  # degrees from straight down (the gripper's x) towards forward (its z)
WRIST_CAMERA_FOVY = 60.0  # degrees, vertical
GRIPPER_BODY = re.compile(r'<body\b[^>]*\bname="robot0:gripper_link"[^>]*>')
HIDDEN_GROUP = 5  # a geom group MuJoCo does not draw by default
COLORS = {"red": "0.85 0.1 0.1 1", "green": "0.1 0.65 0.15 1", "yellow": "0.95 0.8 0.1 1"}

SCENE_XML = """<?xml version="1.0" encoding="utf-8"?>
<mujoco>
  <compiler angle="radian" coordinate="local" meshdir="{assets}/stls/fetch" texturedir="{assets}/textures"/>
  <option timestep="0.002"><flag warmstart="enable"/></option>
  <include file="{assets}/fetch/shared.xml"/>
  <worldbody>{side_camera}
    <geom name="floor0" pos="0.8 0.75 0" size="0.85 0.7 1" type="plane" condim="3" material="floor_mat"/>
    <body name="floor0" pos="0.8 0.75 0">
      <site name="target0" pos="0 0 0.5" size="0.02 0.02 0.02" rgba="0.6 0.1 0.8 1" type="sphere"/>
    </body>
    <include file="{robot}"/>
    <body pos="1.3 0.75 0.2" name="table0">
      <geom size="0.25 0.35 0.2" type="box" mass="2000" material="table_mat"/>
    </body>
{objects}
    <light directional="true" ambient="0.2 0.2 0.2" diffuse="0.8 0.8 0.8" specular="0.3 0.3 0.3"
           castshadow="false" pos="0 0 4" dir="0 0 -1" name="light0"/>
  </worldbody>
  <actuator>
    <position ctrllimited="true" ctrlrange="0 0.2" joint="robot0:l_gripper_finger_joint" kp="30000"
              name="robot0:l_gripper_finger_joint" user="1"/>
    <position ctrllimited="true" ctrlrange="0 0.2" joint="robot0:r_gripper_finger_joint" kp="30000"
              name="robot0:r_gripper_finger_joint" user="1"/>
  </actuator>
</mujoco>
"""

OBJECT_XML = """    <body name="object{i}" pos="{x} 0.5 {z}">
      <joint name="object{i}:joint" type="free" damping="0.01"/>
      <geom size="{h} {h} {h}" type="box" condim="3" name="object{i}" rgba="{rgba}" mass="2"/>
      <site name="object{i}" pos="0 0 0" size="0.02" group="3" rgba="0 0 0 0"/>
    </body>"""


def _cached(prefix: str, xml: str) -> str:
    """Write ``xml`` to a content-addressed cache file ``<prefix>_<digest>.xml`` and return its path."""
    digest = hashlib.sha1(xml.encode()).hexdigest()[:12]
    out_dir = Path(tempfile.gettempdir()) / "lerobot_gstvla_fetch"
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{prefix}_{digest}.xml"
    if not path.exists():
        tmp = out_dir / f".{prefix}_{digest}.{os.getpid()}.xml"
        tmp.write_text(xml)
        os.replace(tmp, path)
    return str(path)


def wrist_camera_xml() -> str:
    """The ``<camera>`` element of the wrist camera, in the gripper link's frame (see WRIST_CAMERA_POS)."""
    a = np.deg2rad(WRIST_CAMERA_PITCH)
    # MuJoCo cameras look along their -z with y up: forward = (cos a, 0, sin a) in the gripper frame, so
    # the camera's x (image right) is -y and its y (image up) is z_cam x x_cam = (-sin a, 0, cos a).
    right, up = (0.0, -1.0, 0.0), (-np.sin(a), 0.0, np.cos(a))
    return WRIST_CAMERA_XML.format(
        name=WRIST_CAMERA,
        pos=" ".join(f"{v:g}" for v in WRIST_CAMERA_POS),
        xyaxes=" ".join(f"{v:.6f}" for v in (*right, *up)),
        fovy=f"{WRIST_CAMERA_FOVY:g}",
    )


def robot_xml_path(wrist_camera: bool) -> str:
    """gymnasium-robotics' Fetch ``robot.xml``, or with ``wrist_camera`` a cached copy with the wrist camera
    added as the first child of the gripper body (nothing else changed)."""
    robot = ASSETS / "fetch" / "robot.xml"
    if not wrist_camera:
        return robot.as_posix()
    text = robot.read_text()
    found = GRIPPER_BODY.findall(text)
    if len(found) != 1:
        raise RuntimeError(f"{robot}: expected one robot0:gripper_link body to attach the wrist camera to")
    patched = GRIPPER_BODY.sub(lambda m: f"{m.group(0)}\n{wrist_camera_xml()}", text, count=1)
    return _cached("robot", patched)


def scene_xml_path(colors: tuple[str, ...], wrist_camera: bool = False, side_camera: bool = False) -> str:
    """Write the scene MJCF for these cubes (and the wrist and side cameras) to a cache file
    (content-addressed) and return its path."""
    objects = "\n".join(
        OBJECT_XML.format(i=i, x=1.1 + 0.1 * i, z=TABLE_TOP_Z + CUBE_HALF, h=CUBE_HALF, rgba=COLORS[c])
        for i, c in enumerate(colors)
    )
    xml = SCENE_XML.format(
        assets=ASSETS.as_posix(),
        robot=robot_xml_path(wrist_camera),
        objects=objects,
        side_camera=SIDE_CAMERA_XML if side_camera else "",
    )
    return _cached("scene", xml)


class FetchScene(MujocoFetchEnv):
    """gymnasium-robotics Fetch physics on a scene with ``len(spec.colors)`` cubes and a target cube index."""

    def __init__(
        self, spec: SceneSpec, width: int, height: int, wrist_camera: bool = False, side_camera: bool = False
    ):
        self.spec_scene = spec
        self.n_objects = len(spec.colors)
        self.target_object = -1 if self.n_objects == 0 else 0
        initial_qpos = {"robot0:slide0": 0.405, "robot0:slide1": 0.48, "robot0:slide2": 0.0}
        for i in range(self.n_objects):
            initial_qpos[f"object{i}:joint"] = [1.1 + 0.1 * i, 0.5, TABLE_TOP_Z + CUBE_HALF, 1, 0, 0, 0]
        super().__init__(
            model_path=scene_xml_path(spec.colors, wrist_camera, side_camera),
            has_object=self.n_objects > 0,
            block_gripper=spec.block_gripper,
            n_substeps=20,
            gripper_extra_height=spec.gripper_extra_height,
            target_in_the_air=spec.goal_in_air_prob > 0,
            target_offset=0.0,
            obj_range=spec.obj_range,
            target_range=spec.target_range,
            distance_threshold=0.05,
            initial_qpos=initial_qpos,
            reward_type="sparse",
            width=width,
            height=height,
        )

    # --- gymnasium-robotics hooks -------------------------------------------------------------
    def _env_setup(self, initial_qpos):
        def named(kind, name):
            return mujoco.mj_name2id(self.model, kind, name)

        joints = [named(mujoco.mjtObj.mjOBJ_JOINT, f"object{i}:joint") for i in range(self.n_objects)]
        self._object_qpos_adr = [int(self.model.jnt_qposadr[j]) for j in joints]
        self.object_geom_ids = [named(mujoco.mjtObj.mjOBJ_GEOM, f"object{i}") for i in range(self.n_objects)]
        self.target_site = named(mujoco.mjtObj.mjOBJ_SITE, "target0")
        mocap = named(mujoco.mjtObj.mjOBJ_BODY, "robot0:mocap")
        self.model.geom_group[self.model.geom_bodyid == mocap] = HIDDEN_GROUP  # the mocap's axis markers
        super()._env_setup(initial_qpos)
        self.height_offset = TABLE_TOP_Z + CUBE_HALF

    def _reset_sim(self):
        self._mujoco.mj_resetData(self.model, self.data)
        self.data.time = self.initial_time
        self.data.qpos[:] = self.initial_qpos
        self.data.qvel[:] = self.initial_qvel
        start_xy = self.initial_gripper_xpos[:2]
        placed: list[np.ndarray] = []
        for adr in self._object_qpos_adr:
            while True:
                xy = start_xy + self.np_random.uniform(
                    -self.spec_scene.obj_range, self.spec_scene.obj_range, 2
                )
                far_from_gripper = np.linalg.norm(xy - start_xy) >= 0.1
                if far_from_gripper and all(
                    np.linalg.norm(xy - p) >= self.spec_scene.min_object_gap for p in placed
                ):
                    break
            placed.append(xy)
            self.data.qpos[adr : adr + 7] = [xy[0], xy[1], self.height_offset, 1.0, 0.0, 0.0, 0.0]
        if self.n_objects > 0:
            self.target_object = int(self.np_random.integers(self.n_objects))
        self._mujoco.mj_forward(self.model, self.data)
        return True

    def _sample_goal(self):
        spec = self.spec_scene
        start = self.initial_gripper_xpos[:3] if self.n_objects == 0 else self.object_pos(self.target_object)
        others = [self.object_pos(i)[:2] for i in range(self.n_objects) if i != self.target_object]
        while True:
            goal = self.initial_gripper_xpos[:3] + self.np_random.uniform(
                -spec.target_range, spec.target_range, 3
            )
            if spec.goal_on_table:
                goal[2] = self.height_offset
            if spec.goal_in_air_prob > 0 and self.np_random.uniform() < spec.goal_in_air_prob:
                goal[2] = self.height_offset + self.np_random.uniform(0, 0.45)
            clear = all(np.linalg.norm(goal[:2] - p) >= spec.min_object_gap for p in others)
            if clear and np.linalg.norm(goal - start) >= spec.min_goal_distance:
                return goal

    def _get_obs(self):
        achieved = self.grip_pos() if self.n_objects == 0 else self.object_pos(self.target_object)
        return {
            "observation": np.zeros(1),
            "achieved_goal": achieved.copy(),
            "desired_goal": self.goal.copy(),
        }

    def _render_callback(self):
        self.place_target_marker()

    # --- state read by the env, the experts and the recorder ----------------------------------
    def place_target_marker(self) -> None:
        """Move the target site to the goal (the parent body sits at ``data.xpos``)."""
        parent = self.model.site_bodyid[self.target_site]
        self.model.site_pos[self.target_site] = self.goal - self.data.xpos[parent]
        self._mujoco.mj_forward(self.model, self.data)

    def grip_pos(self) -> np.ndarray:
        return self._utils.get_site_xpos(self.model, self.data, "robot0:grip").copy()

    def grip_velp(self) -> np.ndarray:
        return self._utils.get_site_xvelp(self.model, self.data, "robot0:grip").copy()

    def grip_quat(self) -> np.ndarray:
        body = self._model_names.body_name2id["robot0:gripper_link"]
        return self.data.xquat[body].copy()

    def finger_qpos_qvel(self) -> tuple[np.ndarray, np.ndarray]:
        qpos, qvel = self._utils.robot_get_obs(self.model, self.data, self._model_names.joint_names)
        return qpos[-2:].copy(), qvel[-2:].copy()

    def object_pose(self, i: int) -> np.ndarray:
        adr = self._object_qpos_adr[i]
        return self.data.qpos[adr : adr + 7].copy()

    def object_pos(self, i: int) -> np.ndarray:
        return self.object_pose(i)[:3]

    def camera_pose(self, name: str = CAMERA) -> tuple[np.ndarray, np.ndarray]:
        cid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        return self.data.cam_xpos[cid].copy(), self.data.cam_xmat[cid].copy()

    def camera_fovy(self, name: str = CAMERA) -> float:
        return float(self.model.cam_fovy[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, name)])
