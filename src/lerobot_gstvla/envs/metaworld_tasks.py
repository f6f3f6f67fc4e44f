"""Meta-World's tasks as LeRobot names them: instructions and difficulty groups read from LeRobot's own
``metaworld_config.json``, plus Meta-World's MT10. Pure Python (imports neither Meta-World nor MuJoCo), so
the EnvConfig validates ``--env.task`` cheaply.
"""

from __future__ import annotations

import json
from functools import cache
from importlib.util import find_spec
from pathlib import Path

FPS = 80  # Meta-World steps at 80 Hz (frame_skip 5 x 2.5 ms), as LeRobot's env declares
EPISODE_LENGTH = 500  # MT1's max_path_length; LeRobot's env runs every episode to at most this
CAMERA = "corner2"  # the camera of LeRobot's env and of lerobot/metaworld_mt50
# LeRobot moves corner2 here (its env's _ensure_env); the orientation stays the XML's
CORNER2_POS = (0.75, 0.075, 0.7)
CORNER2_FOVY = 60.0  # degrees, vertical (metaworld/assets/objects/assets/xyz_base.xml)
# Meta-World's ten-task benchmark (metaworld.env_dict.MT10_V3, in its order): one task of each kind
MT10 = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
)
# "lerobot": Meta-World's render quality (frames equal to LeRobot's env); "fast": lower (envs.metaworld)
RENDER_PROFILES = ("lerobot", "fast")
PREFIX = "metaworld-"  # LeRobot's default task is "metaworld-push-v3"; its env strips the prefix


@cache
def lerobot_config() -> dict:
    """LeRobot's ``lerobot/sim/integrations/metaworld_config.json``: TASK_DESCRIPTIONS,
    DIFFICULTY_TO_TASKS, TASK_NAME_TO_ID, TASK_POLICY_MAPPING."""
    spec = find_spec("lerobot.sim.integrations")
    path = Path(next(iter(spec.submodule_search_locations))) / "metaworld_config.json"
    return json.loads(path.read_text())


def groups() -> dict[str, list[str]]:
    """Group name -> its tasks: LeRobot's difficulty groups (easy, medium, hard, very_hard) and mt10."""
    return {**lerobot_config()["DIFFICULTY_TO_TASKS"], "mt10": list(MT10)}


def resolve(task: str) -> dict[str, list[str]]:
    """``--env.task`` (task names, with or without "metaworld-", and group names, comma-separated) ->
    {name as given: [task, ...]}, the groups lerobot-eval reports; an unknown name is a ValueError."""
    descriptions, known = lerobot_config()["TASK_DESCRIPTIONS"], groups()
    out: dict[str, list[str]] = {}
    for name in (t.strip() for t in task.split(",")):
        if not name:
            continue
        bare = name.removeprefix(PREFIX)
        if bare in known:
            out[bare] = list(known[bare])
        elif bare in descriptions:
            out[bare] = [bare]
        else:
            raise ValueError(
                f"--env.task={task!r}: {name!r} is neither a Meta-World task nor a group; groups: "
                f"{sorted(known)}; tasks: {', '.join(sorted(descriptions))}"
            )
    if not out:
        raise ValueError(f"--env.task={task!r} names no task; e.g. --env.task=mt10 or --env.task=reach-v3")
    return out


def tasks_of(task: str) -> list[str]:
    """Every task ``--env.task`` names, in order, each once."""
    return list(dict.fromkeys(t for ts in resolve(task).values() for t in ts))
