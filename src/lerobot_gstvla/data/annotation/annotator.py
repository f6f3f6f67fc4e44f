"""Offline DA-CoT annotation of one demonstration (docs/method.md §5): c1-c4 per frame from depth, K,
object masks and the end-effector trajectory. Pure NumPy; reading an episode from a dataset is ``data/annotation/episodes.py``, the command ``scripts/annotate.py``.

Everything is in the camera frame (OpenCV axes, metres, radians); layout in :mod:`lerobot_gstvla.dacot.schema`.

- c4 waypoints. Speed s_t = |p_t - p_{t-1}| fps. A phase boundary is a stop (s_t below ``stop_speed``,
  the paper's 0.5 cm/s) or a dip (a local speed minimum below ``dip_ratio`` times the peak speed within
  ``dip_window`` frames on both sides: closed-loop experts sampled at 25 Hz slow down at a phase change
  without halting). Grasp-close = the first boundary at or after the gripper starts closing, or the start
  of the halt it closes in (without a gripper signal: the slowest boundary); pre-grasp = the last boundary
  before the grasp; retract = the first boundary after the grasp, or the last frame when the demonstration ends
  first. Each is [dx, dy, dz, drx, dry, drz]: p_w - p_t and the axis-angle of R_w R_t^T.
- c1 centroid: the centre of the object's 3D box, fitted to its back-projected mask pixels in a frame
  whose first axis is the support plane's normal (RANSAC on a ring of pixels around the object in the
  first frame it is seen) and whose other axes are the principal axes of the points on that plane. The
  visible surface alone is biased towards the camera; the box's extents are spanned by the visible faces,
  and a box whose bottom is within ``rest_gap_m`` of the support is extended down to it (resting object).
  A frame where the object is cut by the image border or by something in front of it gets no measured
  box; the object is then where physics puts it (:func:`carry_hidden`): where it was last seen while
  untouched, carried rigidly with the gripper after a grasp (the gripper closed), and, when it is pushed
  (no grasp), sliding with the gripper's motion along the support plane while the gripper touches it. When
  the instruction names no segmented object but a place (reach: "move the gripper to the purple
  target"), the place is the target and c1 is its position.
- c2: the contact is where the approach ray (pre-grasp -> grasp-close gripper position) first meets the
  object's points in a reference frame (the first one with a c1); the surface there is a local plane fit,
  and the approach normal is the direction into it. Before the grasp the contact keeps its offset to the
  centroid; after it, the contact moves with the gripper.
- c3: place target - centroid; table point below the object - the box's bottom point.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lerobot_gstvla.dacot.schema import DACOT_DIM, SLICES, WAYPOINTS
from lerobot_gstvla.data.annotation.locators import Plane, backproject_depth, support_plane


@dataclass
class AnnotatorConfig:
    stop_speed: float = 0.005  # m/s: the paper's zero-velocity threshold, 0.5 cm/s
    dip_ratio: float = (
        0.5  # a local speed minimum below this fraction of both neighbouring peaks is a boundary
    )
    dip_window: int = 5  # frames on each side searched for those peaks
    gripper_min_drop: float = (
        0.1  # closing onset: the opening falls by this fraction of its range in one frame
    )
    gripper_min_range: float = 0.005  # an opening that varies less than this (gripper units, m) never closes
    min_points: int = 10  # object pixels with valid depth needed for c1
    max_occluded: float = 0.1  # c1 invalid when more of the object's outline than this is hidden or cut
    occlusion_margin_m: float = 0.01  # a neighbour this much closer than the object hides it
    ring_fraction: float = 0.05  # width of the support-plane ring, as a fraction of the shorter image side
    contact_radius_m: float = 0.01  # object points this close to the approach ray count as hits
    normal_radius_m: float = 0.015  # neighbourhood of the local plane fit at the contact
    rest_gap_m: float = (
        0.015  # an object whose lowest point is this close to the support rests on it (0: never)
    )
    pusher_radius_m: float = (
        0.02  # how far beyond its tip point a gripper touches (finger pads, measured on Fetch push)
    )


@dataclass
class Episode:
    """One demonstration as arrays; None where the dataset does not provide the quantity."""

    depth: np.ndarray  # (T, H, W) metres, 0 = invalid
    K: np.ndarray  # (T, 3, 3)
    masks: list  # T entries: (H, W) bool mask of the target object, or None
    fps: float
    ee_pos: np.ndarray | None = None  # (T, 3) camera frame
    ee_rot: np.ndarray | None = None  # (T, 3, 3) camera frame
    gripper: np.ndarray | None = None  # (T,) opening, larger = more open
    place: np.ndarray | None = None  # (T, 3) camera-frame place target, NaN where unknown
    target_is_place: bool = False  # the instruction names no object to act on, only a place (reach)


@dataclass
class EpisodeResult:
    vector: np.ndarray  # (T, 33) float32
    valid: np.ndarray  # (T, 33) bool
    waypoint_frames: dict = field(default_factory=dict)  # "pre_grasp" / "grasp" / "retract" -> frame or None
    surface_centroid: np.ndarray | None = None  # (T, 3) mean of the visible points, NaN where no mask
    occluded: np.ndarray | None = None  # (T,) bool: c1 refused because the outline is hidden


# ---- c4: waypoints ------------------------------------------------------------------------------------


def speeds(ee_pos: np.ndarray, fps: float) -> np.ndarray:
    """(T, 3) positions -> (T,) speed arriving at each frame, m/s (frame 0 copies frame 1)."""
    s = np.linalg.norm(np.diff(ee_pos, axis=0), axis=1) * fps
    return np.concatenate([s[:1], s]) if len(s) else np.zeros(len(ee_pos))


def phase_boundaries(speed: np.ndarray, cfg: AnnotatorConfig) -> list[int]:
    """Frames (interior, sorted) where a motion phase ends: stops and marked dips of the speed."""
    out = []
    w = cfg.dip_window
    for t in range(1, len(speed) - 1):
        if speed[t] < cfg.stop_speed:
            if speed[t - 1] >= cfg.stop_speed:
                out.append(t)  # first frame of a stop
            continue
        if speed[t] <= speed[t - 1] and speed[t] < speed[t + 1]:
            before, after = speed[max(0, t - w) : t].max(), speed[t + 1 : t + 1 + w].max()
            if speed[t] < cfg.dip_ratio * min(before, after):
                out.append(t)
    return out


def closing_onset(gripper: np.ndarray, cfg: AnnotatorConfig) -> int | None:
    """First frame whose opening fell by ``gripper_min_drop`` of the episode's range since the previous one."""
    span = float(gripper.max() - gripper.min())
    if span < cfg.gripper_min_range:  # a held-shut (push) or never-used gripper: its jitter is no grasp
        return None
    drops = np.flatnonzero((gripper[:-1] - gripper[1:]) > cfg.gripper_min_drop * span)
    return int(drops[0] + 1) if len(drops) else None


def find_waypoints(ee_pos: np.ndarray, gripper: np.ndarray | None, fps: float, cfg: AnnotatorConfig) -> dict:
    """-> {"pre_grasp": t | None, "grasp": t | None, "retract": t | None}."""
    speed = speeds(ee_pos, fps)
    bounds = phase_boundaries(speed, cfg)
    onset = closing_onset(gripper, cfg) if gripper is not None else None
    if onset is not None:
        if speed[onset] < cfg.stop_speed:  # closing during a halt: the grasp pose is where the halt began
            grasp = max((b for b in bounds if b <= onset), default=None)
        else:  # closing while still settling: the next boundary
            grasp = min((b for b in bounds if b >= onset), default=None)
        limit = grasp if grasp is None else min(grasp, onset)
    else:
        grasp = min(bounds, key=lambda b: speed[b]) if bounds else None
        limit = grasp
    if grasp is None:
        return {"pre_grasp": None, "grasp": None, "retract": None}
    before = [b for b in bounds if b < limit]
    later = [b for b in bounds if b > grasp]
    retract = later[0] if later else (len(ee_pos) - 1 if len(ee_pos) - 1 > grasp else None)
    return {"pre_grasp": before[-1] if before else None, "grasp": grasp, "retract": retract}


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """Axis-angle (3,) of a rotation matrix (3, 3), angle in [0, pi]."""
    cos = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    angle = float(np.arccos(cos))
    if angle < 1e-8:
        return np.zeros(3)
    if angle > np.pi - 1e-4:  # sin ~ 0: the axis from the symmetric part, (R + I) / 2 = a a^T
        B = (R + np.eye(3)) / 2
        i = int(np.argmax(np.diag(B)))
        return B[:, i] / np.sqrt(B[i, i]) * angle
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return w / (2 * np.sin(angle)) * angle


def waypoint_delta(p_t, R_t, p_w, R_w) -> np.ndarray:
    """[dx, dy, dz, drx, dry, drz] from pose t to waypoint pose w, camera frame."""
    return np.concatenate([p_w - p_t, rotation_vector(R_w @ R_t.T)])


# ---- c1: object box -----------------------------------------------------------------------------------


@dataclass
class ObjectBox:
    centre: np.ndarray  # (3,)
    axes: np.ndarray  # (3, 3) rows: support normal, then the two principal axes on the plane
    lo: np.ndarray  # (3,) box extent along the axes, relative to the origin
    hi: np.ndarray  # (3,)

    @property
    def bottom(self) -> np.ndarray:
        """Centre of the face nearest the support plane (3,)."""
        coords = (self.lo + self.hi) / 2
        coords[0] = self.lo[0]
        return self.axes.T @ coords


def object_box(points: np.ndarray, up: np.ndarray) -> ObjectBox:
    """Box of points (N, 3) with axis 0 = ``up`` (unit) and axes 1-2 = principal axes across it."""
    flat = points - np.outer(points @ up, up)
    a1 = np.linalg.svd(flat - flat.mean(0), full_matrices=False)[2][0]
    a1 = a1 - (a1 @ up) * up
    a1 /= np.linalg.norm(a1)
    axes = np.stack([up, a1, np.cross(up, a1)])
    proj = points @ axes.T  # (N, 3)
    lo, hi = proj.min(0), proj.max(0)
    return ObjectBox(axes.T @ ((lo + hi) / 2), axes, lo, hi)


def rest_on(box: ObjectBox, plane: Plane, gap_m: float) -> ObjectBox:
    """Extend the box down to the support plane when its bottom is within ``gap_m`` of it (the lowest
    object pixels near the table are hidden by the pixel grid or cut by a detector's height threshold)."""
    if not 0 <= plane.height(box.bottom) < gap_m:
        return box
    lo = box.lo.copy()
    lo[0] = -plane.offset  # the plane's coordinate along its own normal
    return ObjectBox(box.axes.T @ ((lo + box.hi) / 2), box.axes, lo, box.hi)


def occluded_fraction(mask: np.ndarray, depth: np.ndarray, margin: float) -> float:
    """Fraction of the mask's outline pixels whose outer neighbour is nearer by ``margin`` or off the image."""
    h, w = mask.shape
    outline, hidden = 0, 0
    for dy, dx in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        ys, xs = np.nonzero(mask)
        ny, nx = ys + dy, xs + dx
        off = (ny < 0) | (ny >= h) | (nx < 0) | (nx >= w)
        ny, nx = np.clip(ny, 0, h - 1), np.clip(nx, 0, w - 1)
        edge = off | ~mask[ny, nx]
        d_out = depth[ny, nx]
        nearer = (d_out > 0) & np.isfinite(d_out) & (d_out < depth[ys, xs] - margin)
        outline += int(edge.sum())
        hidden += int((edge & (off | nearer)).sum())
    return hidden / max(outline, 1)


# ---- c2: contact --------------------------------------------------------------------------------------


def local_normal(points: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray | None:
    """Unit normal (3,) of the plane fitted to the points within ``radius`` of ``centre``, facing the camera."""
    near = points[np.linalg.norm(points - centre, axis=1) < radius]
    if len(near) < 3:
        return None
    n = np.linalg.svd(near - near.mean(0), full_matrices=False)[2][-1]
    return n if n @ centre < 0 else -n


def ray_contact(points: np.ndarray, start: np.ndarray, end: np.ndarray, cfg: AnnotatorConfig):
    """First surface hit of the ray start -> end: (contact (3,), outward normal (3,)) or None.

    Hits are object points within ``contact_radius_m`` of the ray; of the first layer of hits along it, the
    one nearest the ray gets a local plane fit, and the contact is where the ray crosses that plane.
    """
    direction = end - start
    length = np.linalg.norm(direction)
    if length < 1e-6:
        return None
    direction /= length
    rel = points - start
    along = rel @ direction
    off = np.linalg.norm(rel - np.outer(along, direction), axis=1)
    hits = np.flatnonzero((off < cfg.contact_radius_m) & (along > 0))
    if len(hits) == 0:
        return None
    layer = hits[along[hits] < along[hits].min() + cfg.contact_radius_m]  # the first surface the ray meets
    first = points[layer[np.argmin(off[layer])]]  # its point nearest the ray
    n = local_normal(points, first, cfg.normal_radius_m)
    if n is None or abs(n @ direction) < 1e-3:
        return None
    s = ((first - start) @ n) / (direction @ n)
    return start + s * direction, n


# ---- one episode --------------------------------------------------------------------------------------


def _put(vec: np.ndarray, valid: np.ndarray, t: int, name: str, value) -> None:
    value = np.asarray(value, np.float64)
    if np.isfinite(value).all():
        vec[t, SLICES[name]] = value
        valid[t, SLICES[name]] = True


def annotate_episode(ep: Episode, cfg: AnnotatorConfig) -> EpisodeResult:
    """DA-CoT vectors (T, 33) and validity (T, 33) of one demonstration."""
    T = len(ep.depth)
    vec = np.zeros((T, DACOT_DIM), np.float32)
    valid = np.zeros((T, DACOT_DIM), bool)
    surface = np.full((T, 3), np.nan)
    occluded = np.zeros(T, bool)

    clouds = [None] * T  # (N, 3) object points per frame
    plane: Plane | None = None
    for t in range(T):
        if ep.masks[t] is None:
            continue
        points, ok = backproject_depth(ep.depth[t], ep.K[t])
        mask = ep.masks[t] & ok
        if mask.sum() < cfg.min_points:
            continue
        clouds[t] = points[mask]
        surface[t] = clouds[t].mean(0)
        if plane is None:  # the support in the first frame the object is seen (fixed camera)
            width = max(2, round(cfg.ring_fraction * min(ok.shape)))
            plane = support_plane(points, ok, ep.masks[t], width)
        occluded[t] = occluded_fraction(ep.masks[t], ep.depth[t], cfg.occlusion_margin_m) > cfg.max_occluded

    boxes = [None] * T
    for t in range(T):
        if clouds[t] is None or plane is None or occluded[t]:
            continue
        boxes[t] = rest_on(object_box(clouds[t], plane.normal), plane, cfg.rest_gap_m)

    frames = dict.fromkeys(WAYPOINTS)
    if ep.ee_pos is not None:
        frames = find_waypoints(ep.ee_pos, ep.gripper, ep.fps, cfg)
    grasped = ep.gripper is not None and closing_onset(ep.gripper, cfg) is not None
    centres, bottoms = carry_hidden(boxes, ep, frames["grasp"] if grasped else None, plane, cfg)
    for t in range(T):
        if np.isnan(centres[t]).any():
            continue
        _put(vec, valid, t, "centroid", centres[t])
        _put(vec, valid, t, "object_to_table", -plane.height(bottoms[t]) * plane.normal)
        if ep.place is not None:
            _put(vec, valid, t, "object_to_target", ep.place[t] - centres[t])
    if ep.target_is_place and ep.place is not None:  # reach: the place the instruction names is the target
        for t in np.flatnonzero(np.isfinite(ep.place).all(axis=1)):
            _put(vec, valid, t, "centroid", ep.place[t])

    if ep.ee_pos is not None:
        if all(frames[w] is not None for w in WAYPOINTS) and ep.ee_rot is not None:
            for t in range(T):
                for name in WAYPOINTS:
                    w = frames[name]
                    _put(
                        vec,
                        valid,
                        t,
                        name,
                        waypoint_delta(ep.ee_pos[t], ep.ee_rot[t], ep.ee_pos[w], ep.ee_rot[w]),
                    )
        _contact(ep, frames, boxes, clouds, centres, vec, valid, cfg)
    return EpisodeResult(vec, valid, frames, surface, occluded)


def half_of(box: ObjectBox) -> np.ndarray:
    """(3,) half-extents of a box along its axes: support normal, then the two axes on the plane."""
    return (box.hi - box.lo) / 2


def carry_hidden(
    boxes: list, ep: Episode, held_from: int | None, plane: Plane | None, cfg: AnnotatorConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Object centre and bottom point (T, 3) per frame, NaN before it is first seen: the measured box where
    there is one; on a hidden frame, the last estimate moved as physics moves an object:

    - held (after frame ``held_from``, the grasp, if the gripper then reaches into the object: its tip
      within the object's half-extent plus ``pusher_radius_m`` of the centre): rigidly with the gripper,
      ``c_t = e_t + R_t R_g^T (c_g - e_g)`` with ``g`` the grasp frame;
    - otherwise it rests where it was, unless a gripper too narrow to straddle it (its opening below the
      object's width; a gripper without an opening signal counts as closed) has come closer to its centre,
      along the support plane, than the object's half-extent plus ``pusher_radius_m`` while overlapping it
      in height, and moves towards it: then the object slides with the gripper's motion along the plane.
    """
    T = len(boxes)
    centres, bottoms = np.full((T, 3), np.nan), np.full((T, 3), np.nan)
    ref = None  # the last measured box
    for t in range(T):
        if boxes[t] is not None:
            ref = boxes[t]
            centres[t], bottoms[t] = ref.centre, ref.bottom
            continue
        if ref is None or t == 0:
            continue
        c, b = centres[t - 1], bottoms[t - 1]
        if np.isnan(c).any():
            continue
        e = ep.ee_pos  # (T, 3) gripper tip, or None
        g = held_from
        held = (
            g is not None
            and t > g
            and e is not None
            and not np.isnan(centres[g]).any()
            and np.linalg.norm(centres[g] - e[g]) < half_of(ref).max() + cfg.pusher_radius_m
        )
        if held:
            R = np.eye(3) if ep.ee_rot is None else ep.ee_rot[t] @ ep.ee_rot[g].T
            c, b = e[t] + R @ (centres[g] - e[g]), e[t] + R @ (bottoms[g] - e[g])
        elif (
            e is not None
            and plane is not None
            and (ep.gripper is None or ep.gripper[t] < 2 * max(half_of(ref)[1:]))
        ):
            n = plane.normal
            d = c - e[t]
            across = d - (d @ n) * n  # (3,) centre - gripper, along the plane
            half = half_of(ref)
            step = e[t] - e[t - 1]
            step = step - (step @ n) * n  # the gripper's motion along the plane
            touching = (
                abs(d @ n) < half[0] + cfg.pusher_radius_m
                and np.linalg.norm(across) < max(half[1], half[2]) + cfg.pusher_radius_m
            )
            if touching and step @ across > 0:  # moving into it: the object slides with the gripper
                c, b = c + step, b + step
        centres[t], bottoms[t] = c, b
    return centres, bottoms


def _contact(
    ep: Episode,
    frames: dict,
    boxes: list,
    clouds: list,
    centres: np.ndarray,
    vec,
    valid,
    cfg: AnnotatorConfig,
) -> None:
    """c2 on every frame with a c1, from the contact found in the first frame with a box before the grasp."""
    pre, grasp = frames["pre_grasp"], frames["grasp"]
    if pre is None or grasp is None:
        return
    ref = next((t for t in range(grasp + 1) if boxes[t] is not None), None)
    if ref is None:
        return
    hit = ray_contact(clouds[ref], ep.ee_pos[pre], ep.ee_pos[grasp], cfg)
    if hit is None:
        return
    contact, normal = hit
    for t, centre in enumerate(centres):
        if np.isnan(centre).any():
            continue
        if t <= grasp:  # untouched: the contact keeps its place on the object
            point, approach = contact - boxes[ref].centre + centre, -normal
        else:  # held: the contact moves with the gripper
            point = contact + ep.ee_pos[t] - ep.ee_pos[grasp]
            approach = -normal if ep.ee_rot is None else ep.ee_rot[t] @ ep.ee_rot[grasp].T @ -normal
        _put(vec, valid, t, "contact_offset", point - centre)
        _put(vec, valid, t, "approach_normal", approach)
