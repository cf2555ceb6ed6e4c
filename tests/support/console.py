"""Running console scripts from the tests as a user runs them: the virtual environment's
scripts (``BIN``), offline, with headless rendering (``ENV``), and, for the tests that
signal them, the signal dispositions of a terminal (``as_from_a_terminal``)."""

import os
import signal
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent
ENV = dict(os.environ, HF_HUB_OFFLINE="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))


def run(cmd, cwd=None, timeout: float = 900, env: dict | None = None, **kwargs) -> subprocess.CompletedProcess:
    """``cmd`` to the end, its output captured as text (``env`` defaults to ``ENV``)."""
    return subprocess.run([str(part) for part in cmd], cwd=cwd, env=ENV if env is None else env,
                          capture_output=True, text=True, timeout=timeout, **kwargs)


#: The signals the tests send to the processes they start.
SENT_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def as_from_a_terminal(ignored: tuple[int, ...] = ()):
    """A ``preexec_fn`` that starts a process with :data:`SENT_SIGNALS` at their defaults,
    as from a terminal, except ``ignored``: a test run in the background (``nohup``, a
    shell's ``&``) would otherwise hand its children SIGHUP and SIGINT ignored."""
    def dispositions() -> None:
        for sig in SENT_SIGNALS:
            signal.signal(sig, signal.SIG_IGN if sig in ignored else signal.SIG_DFL)

    return dispositions
