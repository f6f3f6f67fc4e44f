"""Where the tests find the repository and this environment's commands."""

import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent  # lerobot-train, lerobot-eval, gstvla-* of this environment
CLI_ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
