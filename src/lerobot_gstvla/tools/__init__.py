"""Generators of the repository's own files, run with ``python -m lerobot_gstvla.tools.<name>``:
``policy_configs`` writes (and with ``--check`` verifies) ``policies_config/``."""
