"""The Fetch RGB-D tasks as data: scene layout, instruction and episode length per task.

Pure Python (no MuJoCo import), so the LeRobot EnvConfig can validate ``--env.task`` cheaply.
"""

from dataclasses import dataclass

FPS = 25  # Fetch: 20 substeps of 2 ms per step
# The cameras of the Fetch scene (lerobot_gstvla.envs.fetch_scene.MJ_CAMERAS): the fixed external camera, one
# on the gripper that moves with it, and a fixed one beside the table. The first camera of an env is the
# reference frame of its state (and of a multi-camera policy), so it must be a fixed one.
CAMERAS = ("front", "wrist", "side")
FIXED_CAMERAS = ("front", "side")
# The radius of the drawn goal marker (metres): Fetch's 2 cm point, up to the 5 cm ball that counts as
# success (FetchScene's distance_threshold), which shows past the arm more often. Drawn only: success is
# the same.
GOAL_MARKER_RADIUS = 0.02
SUCCESS_RADIUS = 0.05
TABLE_TOP_Z = 0.4  # the table body sits at z = 0.2 with a 0.2 half-height box (fetch_scene.SCENE_XML)
CUBE_HALF = 0.025  # cubes are 5 cm


@dataclass(frozen=True)
class SceneSpec:
    """What a task needs from the scene; one per task in :data:`lerobot_gstvla.envs.tasks.TASKS`."""

    colors: tuple[str, ...]  # one cube per colour; empty for reach
    block_gripper: bool  # fingers held shut (reach, push)
    gripper_extra_height: float  # start height of the gripper above the table, metres
    goal_in_air_prob: float  # chance the goal is lifted 0-0.45 m above the table (else on it)
    goal_on_table: bool  # goal z on the table surface (cube centre height) unless lifted
    obj_range: float = 0.15  # cubes start within +-obj_range of the gripper's start xy
    target_range: float = 0.15  # goal within +-target_range of the gripper's start position
    min_object_gap: float = 0.1  # centre distance between cubes, and from the goal to other cubes
    min_goal_distance: float = 0.1  # goal distance from where the task's point starts


@dataclass(frozen=True)
class TaskSpec:
    """A task: its scene, its instruction template and its time limit."""

    scene: SceneSpec
    instruction: str  # "{color}" is replaced by the colour of the cube to act on
    episode_length: int  # steps before truncation; the scripted expert needs well under this


TASKS = {
    "reach": TaskSpec(
        SceneSpec(
            colors=(), block_gripper=True, gripper_extra_height=0.2, goal_in_air_prob=1.0, goal_on_table=False
        ),
        "move the gripper to the purple target",
        50,
    ),
    "push": TaskSpec(
        SceneSpec(
            colors=("red",),
            block_gripper=True,
            gripper_extra_height=0.0,
            goal_in_air_prob=0.0,
            goal_on_table=True,
        ),
        "push the red cube to the purple target",
        100,
    ),
    "pick_place": TaskSpec(
        SceneSpec(
            colors=("red",),
            block_gripper=False,
            gripper_extra_height=0.2,
            goal_in_air_prob=0.5,
            goal_on_table=True,
        ),
        "pick up the red cube and move it to the purple target",
        100,
    ),
    "pick_color": TaskSpec(
        SceneSpec(
            colors=("red", "green", "yellow"),
            block_gripper=False,
            gripper_extra_height=0.2,
            goal_in_air_prob=0.0,
            goal_on_table=True,
        ),
        "pick up the {color} cube and place it on the purple target",
        100,
    ),
}


def check_cameras(cameras) -> tuple[str, ...]:
    """The cameras of an env as a tuple, or a ValueError that says what is wrong with them."""
    cameras = (cameras,) if isinstance(cameras, str) else tuple(cameras)
    unknown = [c for c in cameras if c not in CAMERAS]
    if unknown:
        raise ValueError(
            f"cameras={list(cameras)}: unknown camera(s) {unknown}; the Fetch scene has {list(CAMERAS)} "
            "(--env.cameras='[front,wrist]')"
        )
    if not cameras or len(set(cameras)) != len(cameras):
        raise ValueError(f"cameras={list(cameras)}: name one or more cameras, each once")
    if cameras[0] not in FIXED_CAMERAS:
        raise ValueError(
            f"cameras={list(cameras)}: the first camera is the reference frame of the state and must be a fixed "
            f"camera, one of {list(FIXED_CAMERAS)} (e.g. --env.cameras='[front,{cameras[0]}]')"
        )
    return cameras


def task_spec(task: str) -> TaskSpec:
    if task not in TASKS:
        raise ValueError(f"unknown Fetch task {task!r}; choose one of {sorted(TASKS)} (--env.task=...)")
    return TASKS[task]
