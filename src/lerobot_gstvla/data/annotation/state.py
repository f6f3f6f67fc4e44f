"""DA-CoT targets from a simulator's state (docs/annotation.md, "From the simulator's state"): c1-c4 per
frame from the task object's position, the goal and the end effector's path, with no image. Pure NumPy;
the Meta-World recordings use it (``gstvla-annotate --locator=state``).

Everything ends in the camera frame (OpenCV axes, metres, radians), mapped with world_from_camera per frame.

- c1 centroid: the task object's position (the goal for a task whose instruction names only a place, reach).
- Contact: the first frame the object has moved ``moved_m`` from where it started (the gripper touched it),
  or the frame the gripper starts closing within ``grasp_radius_m`` of the object, whichever is first.
- c2: contact offset = tool centre at the contact - object there (the grasp point, fixed to the object);
  approach normal = unit direction of the tool centre's motion into the contact, from the pre-grasp frame.
- c3: object_to_target = goal - object; object_to_table is left invalid (the state has no object extents,
  so the bottom point is unknown).
- c4: grasp = the contact frame; pre-grasp = the last frame before it with the tool centre at least
  ``approach_m`` from its contact position; retract = the last frame (the demonstration succeeded there).
  Each is [dx, dy, dz, drx, dry, drz] from frame t: p_w - p_t and the axis-angle of R_w R_t^T.
A demonstration whose object never moves and whose gripper never closes near it (reach) has no contact:
c2 and c4 stay invalid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lerobot_gstvla.dacot.schema import DACOT_DIM, WAYPOINTS
from lerobot_gstvla.data.annotation.annotator import EpisodeResult, _put, closing_onset, waypoint_delta


@dataclass
class StateAnnotatorConfig:
    moved_m: float = 0.005  # the object has moved this far from its start: something touches it
    grasp_radius_m: float = 0.05  # a gripper closing this close to the object grasps it
    approach_m: float = 0.05  # the pre-grasp pose is this far from the contact
    gripper_min_drop: float = 0.1  # closing onset: the opening falls by this fraction of its range
    gripper_min_range: float = 0.05  # an opening (0-1) that varies less than this never closes


@dataclass
class StateEpisode:
    """One demonstration's ground truth, world frame (metres)."""

    ee_pos: np.ndarray  # (T, 3) the tool centre
    ee_rot: np.ndarray  # (T, 3, 3) the hand's orientation
    gripper: np.ndarray  # (T,) opening, larger = more open
    object_pos: np.ndarray  # (T, 3) the task object
    goal: np.ndarray  # (T, 3)
    world_from_camera: np.ndarray  # (T, 4, 4) OpenCV axes
    target_is_place: bool = False


def to_camera(points: np.ndarray, world_from_camera: np.ndarray) -> np.ndarray:
    """(T, 3) world points -> (T, 3) in each frame's camera: R^T (p - t)."""
    R, t = world_from_camera[:, :3, :3], world_from_camera[:, :3, 3]
    return np.einsum("tji,tj->ti", R, points - t)


def contact_frame(ep: StateEpisode, cfg: StateAnnotatorConfig) -> int | None:
    """The first frame something touches the object (module docstring), or None."""
    moved = np.flatnonzero(np.linalg.norm(ep.object_pos - ep.object_pos[0], axis=1) > cfg.moved_m)
    candidates = [int(moved[0])] if len(moved) else []
    onset = closing_onset(ep.gripper, cfg)
    if onset is not None and np.linalg.norm(ep.ee_pos[onset] - ep.object_pos[onset]) < cfg.grasp_radius_m:
        candidates.append(onset)
    return min(candidates) if candidates else None


def state_waypoints(ep: StateEpisode, cfg: StateAnnotatorConfig) -> dict:
    """{"pre_grasp", "grasp", "retract"} -> frame or None (module docstring)."""
    grasp = None if ep.target_is_place else contact_frame(ep, cfg)
    if grasp is None:
        return dict.fromkeys(WAYPOINTS)
    far = np.flatnonzero(np.linalg.norm(ep.ee_pos[:grasp] - ep.ee_pos[grasp], axis=1) >= cfg.approach_m)
    pre = int(far[-1]) if len(far) else 0
    return {"pre_grasp": pre, "grasp": grasp, "retract": len(ep.ee_pos) - 1}


def annotate_state_episode(ep: StateEpisode, cfg: StateAnnotatorConfig) -> EpisodeResult:
    """DA-CoT vectors (T, 33) and validity (T, 33) of one demonstration, camera frame."""
    T = len(ep.ee_pos)
    vec = np.zeros((T, DACOT_DIM), np.float32)
    valid = np.zeros((T, DACOT_DIM), bool)
    Twc = ep.world_from_camera
    ee, obj, goal = (to_camera(p, Twc) for p in (ep.ee_pos, ep.object_pos, ep.goal))
    R = np.einsum("tji,tjk->tik", Twc[:, :3, :3], ep.ee_rot)  # camera_from_world @ world rotation
    frames = state_waypoints(ep, cfg)
    centre = goal if ep.target_is_place else obj
    for t in range(T):
        _put(vec, valid, t, "centroid", centre[t])
        if not ep.target_is_place:
            _put(vec, valid, t, "object_to_target", goal[t] - obj[t])
    g = frames["grasp"]
    if g is not None:
        approach = ee[g] - ee[frames["pre_grasp"]]
        norm = np.linalg.norm(approach)
        for t in range(T):
            _put(vec, valid, t, "contact_offset", ee[g] - obj[g])
            if norm > 1e-6:
                _put(vec, valid, t, "approach_normal", approach / norm)
            for name in WAYPOINTS:
                w = frames[name]
                _put(vec, valid, t, name, waypoint_delta(ee[t], R[t], ee[w], R[w]))
    return EpisodeResult(vec, valid, frames)
