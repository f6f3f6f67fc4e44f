"""DA-CoT targets from the simulator's state (data/annotation/state.py) against a hand-worked grasp and a reach."""

import numpy as np
import pytest

from lerobot_gstvla.dacot.schema import SLICES, DaCoT
from lerobot_gstvla.data.annotation.state import (
    StateAnnotatorConfig,
    StateEpisode,
    annotate_state_episode,
    contact_frame,
    state_waypoints,
)


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def grasp_episode() -> StateEpisode:
    """A camera 1 m above the origin looking down (R = diag(1, -1, -1): camera = (x, -y, 1 - z)); the tool
    descends 4 cm a frame onto an object 8 cm up, closes at frame 6 and lifts it 2 cm a frame from frame 7;
    the hand turns 0.1 rad about the world's z at the last frame."""
    ee_z = [0.30, 0.26, 0.22, 0.18, 0.14, 0.10, 0.10, 0.12, 0.14, 0.16]
    obj_z = [0.08] * 7 + [0.10, 0.12, 0.14]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 1.0]
    rots = np.stack([np.eye(3)] * 9 + [rot_z(0.1)])
    return StateEpisode(
        ee_pos=np.array([[0.0, 0.0, z] for z in ee_z]),
        ee_rot=rots,
        gripper=np.array([1.0] * 6 + [0.3] * 4),
        object_pos=np.array([[0.0, 0.0, z] for z in obj_z]),
        goal=np.tile([0.1, 0.2, 0.08], (10, 1)),
        world_from_camera=np.tile(T, (10, 1, 1)),
    )


def test_contact_is_the_closing_near_the_object_before_it_moves():
    ep, cfg = grasp_episode(), StateAnnotatorConfig()
    # the object first moves at frame 7 (2 cm); the gripper closes at frame 6, 2 cm from it: frame 6
    assert contact_frame(ep, cfg) == 6
    # pre-grasp: the last frame at least 5 cm from the contact pose (tool 8 cm above it at frame 3, 4 cm at 4)
    assert state_waypoints(ep, cfg) == {"pre_grasp": 3, "grasp": 6, "retract": 9}


def test_every_thought_in_the_camera_frame_by_hand():
    result = annotate_state_episode(grasp_episode(), StateAnnotatorConfig())
    d = DaCoT.from_vector(result.vector[0], result.valid[0])
    np.testing.assert_allclose(d.centroid, [0, 0, 0.92], atol=1e-6)  # object (0, 0, 0.08) -> (0, 0, 0.92)
    np.testing.assert_allclose(d.contact_offset, [0, 0, -0.02], atol=1e-6)  # tool (0, 0, 0.90) at frame 6
    np.testing.assert_allclose(d.approach_normal, [0, 0, 1], atol=1e-6)  # from 0.82 to 0.90 m deep
    np.testing.assert_allclose(d.object_to_target, [0.1, -0.2, 0.0], atol=1e-6)  # goal (0.1, -0.2, 0.92)
    assert d.object_to_table is None  # no object extents in the state: no bottom point
    np.testing.assert_allclose(d.pre_grasp, [0, 0, 0.12, 0, 0, 0], atol=1e-6)  # 0.82 - 0.70
    np.testing.assert_allclose(d.grasp, [0, 0, 0.20, 0, 0, 0], atol=1e-6)
    # retract: the tool at 0.84 m and the hand turned 0.1 rad about the world's z = the camera's -z
    np.testing.assert_allclose(d.retract, [0, 0, 0.14, 0, 0, -0.1], atol=1e-6)
    last = DaCoT.from_vector(result.vector[9], result.valid[9])
    np.testing.assert_allclose(last.centroid, [0, 0, 0.86], atol=1e-6)  # carried up to 0.14 m
    np.testing.assert_allclose(last.retract, [0, 0, 0, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(last.contact_offset, d.contact_offset, atol=1e-9)  # fixed to the object


def test_reach_names_the_goal_and_has_no_contact():
    ep = grasp_episode()
    ep.target_is_place = True
    result = annotate_state_episode(ep, StateAnnotatorConfig())
    d = DaCoT.from_vector(result.vector[4], result.valid[4])
    np.testing.assert_allclose(d.centroid, [0.1, -0.2, 0.92], atol=1e-6)
    assert d.contact_offset is d.approach_normal is d.object_to_target is d.grasp is None
    assert not result.valid[:, SLICES["pre_grasp"]].any()


def test_an_untouched_object_gives_no_contact():
    ep = grasp_episode()
    ep.object_pos = np.tile([0.0, 0.5, 0.08], (10, 1))  # 50 cm away and never moved
    assert contact_frame(ep, StateAnnotatorConfig()) is None
    result = annotate_state_episode(ep, StateAnnotatorConfig())
    assert result.valid[:, SLICES["centroid"]].all() and not result.valid[:, SLICES["grasp"]].any()


@pytest.mark.parametrize("moved", [0.004, 0.006])
def test_a_push_is_a_contact_once_the_object_moves_past_the_threshold(moved):
    ep = grasp_episode()
    ep.gripper = np.ones(10)  # never closes: a push
    ep.object_pos = np.tile([0.0, 0.0, 0.08], (10, 1))
    ep.object_pos[8:, 0] += moved
    assert contact_frame(ep, StateAnnotatorConfig()) == (8 if moved > 0.005 else None)
