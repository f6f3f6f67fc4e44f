"""A small RGB-D LeRobotDataset for the examples, ray-cast on the fly (no simulator, no download).

A camera looks 45 degrees down at a checkered table with a 5 cm red cube, a green place target and
a grey spherical end effector that moves pre-grasp -> grasp -> retract over each episode. Every
frame has RGB, z-depth in metres, K, a state whose first three entries are the end-effector position
in the camera frame (as in the gstvla_fetch env), a 4-D action and DA-CoT targets (all four thoughts).

    from example_data import make_dataset
    dataset = make_dataset("/tmp/gstvla_example_data")   # LeRobotDataset, depth read in metres
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from lerobot_gstvla.dacot.schema import DACOT_DIM, DaCoT

REPO_ID = "local/gstvla_example"
FPS = 10
SIZE = 128  # the tiny preset's model resolution
FOCAL = 140.0  # pixels
K = np.array([[FOCAL, 0, SIZE / 2], [0, FOCAL, SIZE / 2], [0, 0, 1]], np.float32)
TILT = np.radians(45.0)  # camera pitch below the horizon
CAMERA = np.array([0.02, -0.28, 0.38])  # camera centre, world frame (x right, y forward, z up), metres
# World-from-camera rotation, OpenCV camera axes as columns: x right, y down, z forward.
R_WC = np.stack(
    [[1.0, 0.0, 0.0], [0.0, -np.sin(TILT), -np.cos(TILT)], [0.0, np.cos(TILT), -np.sin(TILT)]], axis=1
)
CUBE_HALF, EE_RADIUS, TARGET_RADIUS = 0.025, 0.02, 0.04
STATE_DIM, ACTION_DIM = 4, 4  # state: ee x, y, z (camera frame), gripper opening
TASKS = ("pick up the red cube and place it on the green target", "put the red cube on the green target")


def to_camera(p_world: np.ndarray) -> np.ndarray:
    return (np.asarray(p_world) - CAMERA) @ R_WC  # R_WC^T (p - C), row vectors


def features() -> dict:
    image = {"shape": (SIZE, SIZE, 3), "names": ["height", "width", "channels"]}
    return {
        "observation.images.front": {"dtype": "image", **image},
        "observation.images.front_depth": {
            "dtype": "image",
            "shape": (SIZE, SIZE, 1),
            "names": image["names"],
            "info": {"is_depth_map": True},
        },
        "observation.intrinsics.front": {"dtype": "float32", "shape": (3, 3), "names": None},
        "observation.state": {
            "dtype": "float32",
            "shape": (STATE_DIM,),
            "names": ["ee_x", "ee_y", "ee_z", "gripper"],
        },
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": ["vx", "vy", "vz", "gripper"]},
        "observation.dacot": {"dtype": "float32", "shape": (DACOT_DIM,), "names": None},
        "observation.dacot_valid": {"dtype": "bool", "shape": (DACOT_DIM,), "names": None},
    }


def render(cube: np.ndarray, target: np.ndarray, ee: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast the scene (world-frame positions): (H, W, 3) uint8 RGB and (H, W, 1) float32 z-depth."""
    j, i = np.meshgrid(np.arange(SIZE) + 0.5, np.arange(SIZE) + 0.5)  # pixel centres (u, v)
    rays_cam = np.stack([(j - K[0, 2]) / FOCAL, (i - K[1, 2]) / FOCAL, np.ones_like(j)], -1)  # z = 1
    rays = rays_cam @ R_WC.T  # (H, W, 3) world directions; travel t along them is the z-depth
    t_hit = np.full((SIZE, SIZE), np.inf)
    rgb = np.zeros((SIZE, SIZE, 3))
    # table z = 0: checkered light wood
    t = -CAMERA[2] / np.where(rays[..., 2] < 0, rays[..., 2], np.nan)
    p = CAMERA + t[..., None] * rays
    hit = np.isfinite(t) & (t > 0)
    checker = (np.floor(p[..., 0] / 0.05) + np.floor(p[..., 1] / 0.05)) % 2
    table = np.where(checker[..., None] > 0, [0.78, 0.68, 0.52], [0.70, 0.60, 0.45])
    on_target = np.hypot(p[..., 0] - target[0], p[..., 1] - target[1]) < TARGET_RADIUS
    table = np.where(on_target[..., None], [0.2, 0.75, 0.3], table)
    t_hit, rgb = np.where(hit, t, t_hit), np.where(hit[..., None], table, rgb)
    # cube: slab intersection with the axis-aligned box
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (cube - CUBE_HALF - CAMERA) / rays, (cube + CUBE_HALF - CAMERA) / rays
    near, far = np.minimum(t0, t1), np.maximum(t0, t1)
    t_near, face = near.max(-1), near.argmax(-1)
    hit = (t_near <= far.min(-1)) & (t_near > 0) & (t_near < t_hit)
    shade = np.array([0.75, 0.6, 1.0])[face]  # side faces darker than the top
    t_hit, rgb = (
        np.where(hit, t_near, t_hit),
        np.where(hit[..., None], shade[..., None] * [0.85, 0.1, 0.1], rgb),
    )
    # end effector: a sphere
    oc = CAMERA - ee
    a, b, c = (rays * rays).sum(-1), 2 * (rays * oc).sum(-1), (oc * oc).sum() - EE_RADIUS**2
    disc = b * b - 4 * a * c
    t = (-b - np.sqrt(np.clip(disc, 0, None))) / (2 * a)
    hit = (disc > 0) & (t > 0) & (t < t_hit)
    normal = (CAMERA + t[..., None] * rays - ee) / EE_RADIUS
    light = 0.35 + 0.65 * np.clip(normal @ np.array([0.3, -0.5, 0.8]), 0, 1)
    t_hit, rgb = np.where(hit, t, t_hit), np.where(hit[..., None], light[..., None] * [0.6, 0.6, 0.65], rgb)
    depth = np.where(np.isfinite(t_hit), t_hit, 0.0).astype(np.float32)[..., None]  # 0 = nothing hit
    return (np.clip(rgb, 0, 1) * 255).astype(np.uint8), depth


def ee_path(cube: np.ndarray, frames: int) -> np.ndarray:
    """(frames, 3) world positions: start -> above the cube -> at the cube -> lifted."""
    keys = np.stack([cube + [0.12, -0.08, 0.25], cube + [0, 0, 0.10], cube, cube + [0, 0, 0.15]])
    s = np.linspace(0, len(keys) - 1, frames)
    k = np.minimum(s.astype(int), len(keys) - 2)
    return keys[k] + (s - k)[:, None] * (keys[k + 1] - keys[k])


def dacot_target(cube: np.ndarray, target: np.ndarray, ee: np.ndarray) -> DaCoT:
    """The DA-CoT of a frame, every vector in the camera frame."""
    R_cw = R_WC.T
    ee_c = to_camera(ee)
    rel = {
        name: tuple(to_camera(cube + lift) - ee_c) + (0.0, 0.0, 0.0)
        for name, lift in (("pre_grasp", [0, 0, 0.10]), ("grasp", [0, 0, 0]), ("retract", [0, 0, 0.15]))
    }
    return DaCoT(
        centroid=tuple(to_camera(cube)),
        contact_offset=tuple(R_cw @ [0, 0, CUBE_HALF]),
        approach_normal=tuple(R_cw @ [0, 0, -1.0]),
        object_to_target=tuple(R_cw @ (np.array([target[0], target[1], CUBE_HALF]) - cube)),
        object_to_table=(0.0, 0.0, 0.0),
        **rel,
    )


def make_dataset(root: str | Path, episodes: int = 2, frames: int = 8, seed: int = 0):
    """Write ``episodes`` x ``frames`` frames under ``root`` (replaced if present) and open it with depth
    in metres."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if root.exists():
        shutil.rmtree(root)
    ds = LeRobotDataset.create(
        repo_id=REPO_ID, fps=FPS, features=features(), root=root, robot_type="example", use_videos=False
    )
    rng = np.random.default_rng(seed)
    for e in range(episodes):
        cube = np.array([rng.uniform(-0.08, 0.0), rng.uniform(0.05, 0.12), CUBE_HALF])
        target = np.array([rng.uniform(0.06, 0.12), rng.uniform(0.1, 0.18), 0.0])
        path = ee_path(cube, frames + 1)
        for t in range(frames):
            rgb, depth = render(cube, target, path[t])
            gripper = 1.0 if t < frames // 2 else 0.4
            velocity = (to_camera(path[t + 1]) - to_camera(path[t])) * FPS
            vec, valid = dacot_target(cube, target, path[t]).to_vector()
            ds.add_frame(
                {
                    "observation.images.front": rgb,
                    "observation.images.front_depth": depth,
                    "observation.intrinsics.front": K.copy(),
                    "observation.state": np.array([*to_camera(path[t]), gripper], np.float32),
                    "action": np.array([*velocity, gripper], np.float32),
                    "observation.dacot": vec,
                    "observation.dacot_valid": valid,
                    "task": TASKS[e % len(TASKS)],
                }
            )
        ds.save_episode()
    ds.finalize()
    return LeRobotDataset(REPO_ID, root=root, depth_output_unit="m")
