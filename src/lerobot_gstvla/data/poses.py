"""Rigid poses of the simulated tasks, in NumPy: OpenCV camera poses, frame changes, quaternions, projection.

The camera model itself (K from a field of view, back-projection, resizing) lives in one place,
:mod:`lerobot_gstvla.model.geometry`; this module adds the extrinsics the simulators and the annotator
need. Conventions (those of :mod:`lerobot_gstvla.model.geometry`):
- OpenCV camera axes: x right, y down, z forward; metres.
- Pixel coordinates are continuous, the image spans [0, W] x [0, H]; the centre of pixel (row i,
  column j) is at (u, v) = (j + 0.5, i + 0.5), so a centred camera has (cx, cy) = (W / 2, H / 2).
- Poses are 7-vectors ``[x, y, z, qw, qx, qy, qz]`` (quaternion scalar first, as MuJoCo stores it).
- ``world_from_camera`` is the 4x4 transform taking camera-frame points to world points.

Pure functions with no MuJoCo import, so the annotation tool can reuse them on stored data.
"""

import numpy as np

# MuJoCo (and OpenGL) cameras look along -z with y up; OpenCV looks along +z with y down.
MUJOCO_TO_OPENCV = np.diag([1.0, -1.0, -1.0])


def world_from_mujoco_camera(cam_xpos: np.ndarray, cam_xmat: np.ndarray) -> np.ndarray:
    """4x4 world_from_camera in OpenCV axes, from MuJoCo's ``data.cam_xpos`` (3,) and ``data.cam_xmat`` (9,)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(cam_xmat, dtype=np.float64).reshape(3, 3) @ MUJOCO_TO_OPENCV
    T[:3, 3] = cam_xpos
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    R, t = T[:3, :3], T[:3, 3]
    inv = np.eye(4)
    inv[:3, :3] = R.T
    inv[:3, 3] = -R.T @ t
    return inv


def camera_from_world(points_world: np.ndarray, world_from_camera: np.ndarray) -> np.ndarray:
    """Points (..., 3) in world metres -> (..., 3) in the OpenCV camera frame."""
    T = invert_pose(world_from_camera)
    return np.asarray(points_world) @ T[:3, :3].T + T[:3, 3]


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a unit quaternion ``[w, x, y, z]``."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def mat_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``[w, x, y, z]`` with w >= 0 of a rotation matrix (3, 3) (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = np.zeros(4)
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q)
    return q if q[0] >= 0 else -q


def project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (..., 3) -> continuous pixel coordinates (..., 2) as (u, v)."""
    p = np.asarray(points_cam, dtype=np.float64)
    uvw = p @ np.asarray(K, dtype=np.float64).T
    return uvw[..., :2] / uvw[..., 2:3]
