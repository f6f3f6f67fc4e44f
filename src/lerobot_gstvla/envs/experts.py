"""Scripted experts for the Fetch RGB-D tasks: closed-loop waypoint controllers on the simulator state.

Each expert reads :meth:`lerobot_gstvla.envs.fetch.GstvlaFetchEnv.sim_state` (world frame, metres) and
returns Fetch's native action ``(dx, dy, dz, gripper)`` in [-1, 1]: the end-effector displacement in the
world frame in units of 5 cm per step, and +1 opens / -1 closes the fingers. ``expert.phase`` is the id
of the current phase, an index into ``expert.PHASES``, recorded per frame as ``sim.expert_phase``.
"""

import numpy as np

STEP_M = 0.05  # Fetch moves the end-effector by at most 5 cm per action unit


def _move(ee: np.ndarray, target: np.ndarray, gain: float = 0.8, limit: float = 1.0) -> np.ndarray:
    """Displacement action (3,) that closes ``gain`` of the gap to ``target`` in one step, clipped."""
    return np.clip(gain * (target - ee) / STEP_M, -limit, limit)


class ReachExpert:
    """Move the gripper straight to the goal."""

    PHASES = ("move", "hold")

    def __init__(self):
        self.phase = 0

    def act(self, s: dict) -> np.ndarray:
        self.phase = 0 if np.linalg.norm(s["goal"] - s["ee_pos"]) > 0.01 else 1
        return np.append(_move(s["ee_pos"], s["goal"]), 0.0)


class PushExpert:
    """Push the cube along the cube-to-goal line with the closed fingers, re-aligning when it drifts, and
    stop once the cube is on the goal."""

    PHASES = ("lift", "above_prepush", "descend", "push", "hold")
    ON_GOAL = 0.01  # cube-to-goal distance (xy) at which pushing stops
    CONTACT = 0.055  # grip-site to cube-centre distance when standing off behind the cube
    CLEARANCE = 0.06  # height above the cube centre when moving around it

    def __init__(self):
        self.phase = 0

    def act(self, s: dict) -> np.ndarray:
        ee, obj, goal = s["ee_pos"], s["object_poses"][s["target_object"], :3], s["goal"]
        if self.phase >= 3 and np.linalg.norm(goal[:2] - obj[:2]) < self.ON_GOAL:
            self.phase = 4
            return np.zeros(4)
        if self.phase == 4:  # the cube left the goal: push again
            self.phase = 3
        d = goal[:2] - obj[:2]
        d = d / max(np.linalg.norm(d), 1e-6)
        prepush = np.array([*(obj[:2] - self.CONTACT * d), obj[2]])
        rel = ee[:2] - obj[:2]
        behind = -rel @ d  # distance of the gripper behind the cube along the push line
        lateral = abs(rel[0] * d[1] - rel[1] * d[0])
        if self.phase == 3 and (lateral > 0.02 or behind < 0.01):
            self.phase = 0
        if self.phase == 0:  # rise first so that moving around the cube never sweeps through it
            target = np.array([*ee[:2], obj[2] + self.CLEARANCE])
            if ee[2] > obj[2] + self.CLEARANCE - 0.01:
                self.phase = 1
        if self.phase == 1:
            target = prepush + [0, 0, self.CLEARANCE]
            if np.linalg.norm(ee[:2] - prepush[:2]) < 0.01:
                self.phase = 2
        if self.phase == 2:
            target = prepush
            if abs(ee[2] - prepush[2]) < 0.01:
                self.phase = 3
        if self.phase == 3:
            target = np.array([*(obj[:2] + 0.02 * d), obj[2]])
            target[:2] -= 0.5 * (ee[:2] - obj[:2] + behind * d)  # pull back onto the push line
            return np.append(_move(ee, target, limit=0.3), 0.0)
        return np.append(_move(ee, target), 0.0)


class PickPlaceExpert:
    """Grasp the named cube from above, carry it to the goal and hold it there."""

    PHASES = ("approach", "descend", "grasp", "transport", "hold")
    APPROACH_HEIGHT = 0.08  # above the cube centre before descending
    GRASP_STEPS = 4  # steps with the fingers closing before lifting

    def __init__(self):
        self.phase = 0
        self._closing = 0

    def act(self, s: dict) -> np.ndarray:
        ee, obj, goal = s["ee_pos"], s["object_poses"][s["target_object"], :3], s["goal"]
        held = np.linalg.norm(obj - ee) < 0.03
        if self.phase >= 3 and not held:
            self.phase, self._closing = 0, 0
        if self.phase == 0:
            target, grip = obj + [0, 0, self.APPROACH_HEIGHT], 1.0
            if np.linalg.norm(ee[:2] - obj[:2]) < 0.01:
                self.phase = 1
        if self.phase == 1:
            target, grip = obj, 1.0
            if np.linalg.norm(ee - obj) < 0.01:
                self.phase = 2
        if self.phase == 2:
            target, grip = obj, -1.0
            self._closing += 1
            if self._closing >= self.GRASP_STEPS:
                self.phase = 3
        if self.phase == 3:
            target, grip = goal + (ee - obj), -1.0
            if np.linalg.norm(goal - obj) < 0.01:
                self.phase = 4
        if self.phase == 4:
            target, grip = goal + (ee - obj), -1.0
        return np.append(_move(ee, target), grip)


def make_expert(task: str):
    """A fresh scripted expert for a task of :data:`lerobot_gstvla.envs.tasks.TASKS`."""
    experts = {
        "reach": ReachExpert,
        "push": PushExpert,
        "pick_place": PickPlaceExpert,
        "pick_color": PickPlaceExpert,
    }
    if task not in experts:
        raise ValueError(f"no scripted expert for task {task!r}; choose one of {sorted(experts)}")
    return experts[task]()
