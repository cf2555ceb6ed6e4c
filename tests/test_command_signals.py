"""A process running a LeRobot command (``lerobot_commands.run``) passes SIGTERM, SIGINT
and SIGHUP on to it and waits for it: stopping the parent leaves no orphaned child."""

import os
import signal
import subprocess
import sys
import time

import pytest

CHILD = "import os, sys, time; open(sys.argv[1], 'w').write(str(os.getpid())); time.sleep(120)"


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP], ids=lambda s: s.name)
def test_a_signal_to_the_parent_stops_the_child_first(tmp_path, sig):
    pid_file = tmp_path / "child.pid"
    parent = subprocess.Popen([sys.executable, "-c", (
        "import sys\nfrom pathlib import Path\nfrom lerobot_imagine.commands.lerobot_commands import run\n"
        f"run([sys.executable, '-c', {CHILD!r}, {str(pid_file)!r}], Path({str(tmp_path / 'log.txt')!r}))\n")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not (pid_file.is_file() and pid_file.read_text()):
        assert parent.poll() is None and time.time() < deadline, parent.communicate()
        time.sleep(0.02)
    child = int(pid_file.read_text())
    parent.send_signal(sig)
    _, err = parent.communicate(timeout=60)
    # The parent ends as that signal ends it (Ctrl-C: by KeyboardInterrupt), after the child.
    assert parent.returncode == -sig, err[-2000:]
    assert sig != signal.SIGINT or "KeyboardInterrupt" in err
    assert not alive(child)
