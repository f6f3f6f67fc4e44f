"""Simulated RGB-D tasks registered for LeRobot: gymnasium ids ``gstvla_fetch/<task>`` and the
``gstvla_fetch``, ``gstvla_libero`` and ``gstvla_metaworld`` EnvConfigs. Importing this package imports
neither MuJoCo, LIBERO nor Meta-World."""

import gymnasium as gym

from lerobot_gstvla.envs.configs import (
    GstvlaFetchEnvConfig,
    GstvlaLiberoEnvConfig,
    GstvlaMetaworldEnvConfig,
    gym_id,
)
from lerobot_gstvla.envs.tasks import TASKS

for _task in TASKS:
    if gym_id(_task) not in gym.registry:
        gym.register(
            gym_id(_task), entry_point="lerobot_gstvla.envs.fetch:GstvlaFetchEnv", kwargs={"task": _task}
        )

__all__ = ["GstvlaFetchEnvConfig", "GstvlaLiberoEnvConfig", "GstvlaMetaworldEnvConfig", "TASKS", "gym_id"]
