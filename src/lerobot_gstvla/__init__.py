"""GST-VLA as a LeRobot policy plugin: all of the code.

Importing this package registers nothing and imports neither LeRobot nor gymnasium, so the method in
:mod:`lerobot_gstvla.model` (and :mod:`lerobot_gstvla.dacot`) can be used without them. The registrations
with LeRobot's registries (the ``gstvla`` policy config, the plugin's processor steps, the
``gstvla_fetch`` / ``gstvla_libero`` EnvConfigs and their gymnasium ids) run when
:mod:`lerobot_policy_gstvla` is imported, which LeRobot's plugin discovery does; each module that LeRobot
resolves by name (``configuration_gstvla``, ``processor_gstvla``, ``envs``) also registers its own part
when imported.
"""

__version__ = "0.1.0"

# The policy API, imported on first use (importing it registers "gstvla" and the processor steps).
_LAZY = {
    "GSTVLAConfig": "lerobot_gstvla.policy.configuration_gstvla",
    "make_gstvla_pre_post_processors": "lerobot_gstvla.policy.processor_gstvla",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["GSTVLAConfig", "make_gstvla_pre_post_processors", "__version__"]
