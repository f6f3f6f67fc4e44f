"""Depth-only RGB-D scenes rendered by MuJoCo: random table-top objects seen from random camera poses.

Stage 1 of GST-VLA learns the Gaussian field from RGB-D scene datasets (ScanNet, Hypersim, ARKitScenes),
none of which this project can download offline. These scenes stand in for them as test and demo data:
a table (random size, colour and height) on a floor, 3-8 objects of random shape (box, sphere, cylinder,
capsule, ellipsoid), size, colour and pose on or above it, random lighting, and cameras placed on a
sphere around a point of the table top, looking at it. Each frame is an exact pinhole image pair: RGB
(H, W, 3) uint8, z-depth (H, W) float32 metres (0 where the ray hits nothing), K (3, 3) and the pose
world_from_camera (4, 4, OpenCV axes).

``render_scene(seed)`` is deterministic in its seed; :mod:`lerobot_gstvla.data.rgbd` writes the frames in the
ScanNet layout that ``gstvla-convert-rgbd`` reads.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from lerobot_gstvla.data.poses import world_from_mujoco_camera
from lerobot_gstvla.model.geometry import intrinsics_from_fovy

SHAPES = ("box", "sphere", "cylinder", "capsule", "ellipsoid")


@dataclass(frozen=True)
class SceneFrame:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 z-depth in metres, 0 = no hit
    K: np.ndarray  # (3, 3) float64
    world_from_camera: np.ndarray  # (4, 4) float64, OpenCV camera axes


def _rgba(rng: np.random.Generator) -> str:
    r, g, b = rng.uniform(0.05, 0.95, 3)
    return f"{r:.3f} {g:.3f} {b:.3f} 1"


def scene_xml(rng: np.random.Generator, fovy: float) -> str:
    """MJCF of one random table-top scene with a free camera ``view`` (moved per frame)."""
    hx, hy = rng.uniform(0.35, 0.7), rng.uniform(0.3, 0.55)
    top = rng.uniform(0.4, 0.8)
    objects = []
    for i in range(int(rng.integers(3, 9))):
        shape = SHAPES[int(rng.integers(len(SHAPES)))]
        s = rng.uniform(0.015, 0.08, 3)
        size = {
            "box": f"{s[0]:.3f} {s[1]:.3f} {s[2]:.3f}",
            "sphere": f"{s[0]:.3f}",
            "cylinder": f"{s[0]:.3f} {s[2]:.3f}",
            "capsule": f"{s[0]:.3f} {s[2]:.3f}",
            "ellipsoid": f"{s[0]:.3f} {s[1]:.3f} {s[2]:.3f}",
        }[shape]
        half_z = {"box": s[2], "sphere": s[0], "cylinder": s[2], "capsule": s[0] + s[2], "ellipsoid": s[2]}
        x, y = rng.uniform(-0.8, 0.8) * hx, rng.uniform(-0.8, 0.8) * hy
        # most objects rest on the table, some float above it (depth edges in free space)
        z = top + half_z[shape] + (rng.uniform(0.05, 0.3) if rng.random() < 0.2 else 0.0)
        yaw = rng.uniform(0, 360)
        objects.append(
            f'<geom name="obj{i}" type="{shape}" size="{size}" pos="{x:.3f} {y:.3f} {z:.3f}" '
            f'euler="0 0 {yaw:.1f}" rgba="{_rgba(rng)}"/>'
        )
    light = rng.uniform(-1.0, 1.0, 2)
    return f"""
<mujoco>
  <compiler angle="degree"/>
  <visual><global offwidth="1024" offheight="1024" fovy="{fovy}"/><quality shadowsize="1024"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="64" height="64"
             rgb1="{_rgba(rng)[:-2]}" rgb2="{_rgba(rng)[:-2]}"/>
    <material name="floor" texture="grid" texrepeat="6 6"/>
  </asset>
  <worldbody>
    <light pos="{light[0]:.2f} {light[1]:.2f} 3" dir="{-light[0]:.2f} {-light[1]:.2f} -3" diffuse="0.8 0.8 0.8"/>
    <light pos="0 0 4" dir="0 0 -1" diffuse="0.3 0.3 0.3" castshadow="false"/>
    <geom name="floor" type="plane" size="4 4 0.1" material="floor"/>
    <geom name="table" type="box" size="{hx:.3f} {hy:.3f} 0.02" pos="0 0 {top - 0.02:.3f}" rgba="{_rgba(rng)}"/>
    <geom name="leg" type="cylinder" size="0.04 {top / 2:.3f}" pos="0 0 {top / 2:.3f}" rgba="0.3 0.3 0.3 1"/>
    {"".join(objects)}
  </worldbody>
</mujoco>"""


def render_scene(
    seed: int, frames: int = 8, height: int = 128, width: int = 128, fovy: float = 45.0
) -> list[SceneFrame]:
    """``frames`` views of the random scene of ``seed``; the camera looks at a random point of the table
    top from 0.5-1.4 m, 20-75 degrees above the horizon, any azimuth."""
    rng = np.random.default_rng(seed)
    model = mujoco.MjModel.from_xml_string(scene_xml(rng, fovy))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    top = float(model.geom("table").pos[2] + model.geom("table").size[2])
    far = model.vis.map.zfar * model.stat.extent
    K = intrinsics_from_fovy(fovy, height, width).double().numpy()
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    out = []
    with mujoco.Renderer(model, height, width) as renderer:
        for _ in range(frames):
            cam.lookat[:] = [rng.uniform(-0.25, 0.25), rng.uniform(-0.2, 0.2), top]
            cam.distance = rng.uniform(0.5, 1.4)
            cam.azimuth = rng.uniform(0, 360)
            cam.elevation = -rng.uniform(20, 75)
            renderer.update_scene(data, camera=cam)
            rgb = renderer.render().copy()
            renderer.enable_depth_rendering()
            depth = renderer.render().astype(np.float32)
            renderer.disable_depth_rendering()
            depth[~np.isfinite(depth) | (depth >= 0.999 * far)] = 0.0
            gl = renderer.scene.camera[0]  # the OpenGL camera of this frame: position, forward, up
            forward, up = np.asarray(gl.forward, np.float64), np.asarray(gl.up, np.float64)
            # MuJoCo camera axes: x right, y up, z backwards (its xmat columns)
            xmat = np.stack([np.cross(forward, up), up, -forward], axis=1)
            pose = world_from_mujoco_camera(np.asarray(gl.pos, np.float64), xmat.reshape(-1))
            out.append(SceneFrame(rgb, depth, K.copy(), pose))
    return out
