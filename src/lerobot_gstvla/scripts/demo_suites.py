"""The suites of ``gstvla-demo``: what differs between the Fetch tasks and Meta-World, as data.

The pipeline (record -> annotate -> three stages -> lerobot-eval -> report, scripts/demo.py) is the same
for every suite; a suite names its env and its defaults, how its recordings are annotated, which
experiments apply to it and the published results its table is printed beside.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class PublishedRow:
    """A published success rate per column (percent), as its paper reports it."""

    name: str
    source: str
    values: dict[str, float]


@dataclass(frozen=True)
class Suite:
    name: str
    env_type: str  # --env.type of every command
    camera: str  # the camera the policy reads first and the annotator uses
    tasks: str  # default --tasks
    episodes: int  # default training demonstrations (cycling through the tasks)
    heldout_episodes: int  # default held-out demonstrations (DA-CoT accuracy)
    eval_episodes: int  # default evaluation episodes per task
    annotate_flags: tuple[str, ...] = ()  # gstvla-annotate's flags beyond the datasets
    segmentation: bool = True  # the recordings carry sim.segmentation masks (dropped for training)
    fetch_scene: bool = False  # the Fetch scene's flags apply (cameras, goal marker, state velocity, DART)
    confidence: bool = False  # the DA-CoT-at-reset experiment (experiments.cot_success) runs on it
    # the published rows printed beside the measured table, and the groups of tasks they report
    # (group -> tasks), read when the table is made
    published: tuple[PublishedRow, ...] = ()
    difficulty_groups: Callable[[], dict[str, tuple[str, ...]]] | None = None


# SmolVLA (Shukor et al., arXiv 2506.01844), Table 2: Meta-World MT50, 10 episodes per task, success in %
# per LeRobot difficulty group and their average
SMOLVLA_TABLE2 = "SmolVLA paper (arXiv 2506.01844), Table 2: MT50, 10 episodes per task"
METAWORLD_PUBLISHED = (
    PublishedRow(
        "Diffusion Policy",
        SMOLVLA_TABLE2,
        {"easy": 23.1, "medium": 10.7, "hard": 1.9, "very_hard": 6.1, "average": 10.5},
    ),
    PublishedRow(
        "TinyVLA",
        SMOLVLA_TABLE2,
        {"easy": 77.6, "medium": 21.5, "hard": 11.4, "very_hard": 15.8, "average": 31.6},
    ),
    PublishedRow(
        "pi0 (3.5B)",
        SMOLVLA_TABLE2,
        {"easy": 80.4, "medium": 40.9, "hard": 36.7, "very_hard": 44.0, "average": 50.5},
    ),
    PublishedRow(
        "SmolVLA (0.45B)",
        SMOLVLA_TABLE2,
        {"easy": 82.5, "medium": 41.8, "hard": 45.0, "very_hard": 60.0, "average": 57.3},
    ),
)


def _metaworld_groups() -> dict[str, tuple[str, ...]]:
    from lerobot_gstvla.envs.metaworld_tasks import lerobot_config

    return {k: tuple(v) for k, v in lerobot_config()["DIFFICULTY_TO_TASKS"].items()}


SUITES = {
    "fetch": Suite(
        name="fetch",
        env_type="gstvla_fetch",
        camera="front",
        tasks="reach,push,pick_place,pick_color",
        episodes=96,
        heldout_episodes=8,
        eval_episodes=20,
        fetch_scene=True,
        confidence=True,
    ),
    # MT10 (Meta-World's ten-task set: one task of each kind; 7 easy, 1 medium, 2 hard in LeRobot's groups)
    # rather than a difficulty group: easy's 28 tasks at 10 evaluation episodes each would take about 2.5x the
    # evaluation time, and a group of one difficulty shows nothing of the others. 15 demonstrations per task
    # (the Hub dataset has 50) keep recording near 10 min on two cores.
    "metaworld": Suite(
        name="metaworld",
        env_type="gstvla_metaworld",
        camera="corner2",
        tasks="mt10",
        episodes=150,
        heldout_episodes=10,
        eval_episodes=10,
        annotate_flags=("--camera=corner2", "--locator=state"),
        segmentation=False,
        published=METAWORLD_PUBLISHED,
        difficulty_groups=_metaworld_groups,
    ),
}


def suite(name: str) -> Suite:
    if name not in SUITES:
        raise ValueError(f"--suite={name!r}; choose one of {sorted(SUITES)}")
    return SUITES[name]
