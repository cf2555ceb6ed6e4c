"""Running console scripts from the tests as a user runs them: the virtual environment's
scripts (``BIN``), offline, with headless rendering (``ENV``)."""

import os
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent
ENV = dict(os.environ, HF_HUB_OFFLINE="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))


def run(cmd, cwd=None, timeout: float = 900, env: dict | None = None, **kwargs) -> subprocess.CompletedProcess:
    """``cmd`` to the end, its output captured as text (``env`` defaults to ``ENV``)."""
    return subprocess.run([str(part) for part in cmd], cwd=cwd, env=ENV if env is None else env,
                          capture_output=True, text=True, timeout=timeout, **kwargs)
