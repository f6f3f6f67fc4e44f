"""Discovery entry for LeRobot.

LeRobot imports every installed distribution whose name starts with ``lerobot_policy_`` by that name;
importing this package runs the registrations of :mod:`lerobot_gstvla` with LeRobot's registries: the
``gstvla`` policy config, the processor steps, and the simulated environments (``--env.type=gstvla_fetch``,
``--env.type=gstvla_libero`` and the gymnasium ids ``gstvla_fetch/<task>``). ``lerobot_gstvla`` itself
registers nothing, so that ``lerobot_gstvla.model`` stays free of LeRobot (docs/design.md, Packaging).
"""

from lerobot_gstvla import __version__, envs  # noqa: F401  (registers the EnvConfigs and gym ids)
from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig  # (registers "gstvla")
from lerobot_gstvla.policy.processor_gstvla import make_gstvla_pre_post_processors  # (registers the steps)
from lerobot_gstvla.robot import (
    packed_depth,  # noqa: F401  (registers --robot.type=so10x_follower_packed_depth)
    realsense,  # noqa: F401  (registers the camera type intelrealsense_aligned)
)

__all__ = ["GSTVLAConfig", "make_gstvla_pre_post_processors", "__version__"]
