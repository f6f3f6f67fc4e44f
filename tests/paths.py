"""Where the tests find the repository and this environment's commands."""

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent  # lerobot-train, lerobot-eval, gstvla-* of this environment
CLI_ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def fresh_interpreter(code: str) -> str:
    """Runs ``code`` in a new interpreter of this environment (this one's PYTHONPATH) and returns the last
    line it printed; a failure shows its stderr."""
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    return run.stdout.strip().splitlines()[-1]
