"""The EnvHub entry of this package's simulated RGB-D tasks.

LeRobot's EnvHub integration loads this file from its folder (``hub_path="<folder>:env.py"``, set by the
``sim_settings()`` of :mod:`lerobot_gstvla.envs.configs`) and calls ``make_env``; the envs themselves are
built by :func:`lerobot_gstvla.envs.configs.make_envs`.
"""

from lerobot_gstvla.envs.configs import make_envs


def make_env(n_envs: int = 1, use_async_envs: bool = False, cfg=None, env: str = "fetch", **kwargs):
    """``{task: {task_id: vector env}}``; LeRobot decides sync or async when it builds the envs it runs."""
    return make_envs(env, n_envs, **kwargs)
