"""A process running a LeRobot command (``lerobot_commands.run``) passes SIGTERM, SIGINT
and SIGHUP on to it and waits for it: stopping the parent leaves no orphaned child."""

import os
import signal
import subprocess
import sys
import time

import pytest
from support.console import as_from_a_terminal

from lerobot_imagine.recording.record import StopOnSignals

CHILD = "import os, sys, time; open(sys.argv[1], 'w').write(str(os.getpid())); time.sleep(120)"


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def start_parent(tmp_path, ignored: tuple[int, ...] = ()) -> tuple[subprocess.Popen, int]:
    """A process running a LeRobot-like child through ``run``, started as from a terminal
    except for the ``ignored`` signals; returns it and its child's pid."""
    pid_file = tmp_path / "child.pid"
    parent = subprocess.Popen([sys.executable, "-c", (
        "import sys\nfrom pathlib import Path\nfrom lerobot_imagine.lerobot_runs import run\n"
        f"run([sys.executable, '-c', {CHILD!r}, {str(pid_file)!r}], Path({str(tmp_path / 'log.txt')!r}))\n")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=as_from_a_terminal(ignored))
    deadline = time.time() + 60
    while not (pid_file.is_file() and pid_file.read_text()):
        assert parent.poll() is None and time.time() < deadline, parent.communicate()
        time.sleep(0.02)
    return parent, int(pid_file.read_text())


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP], ids=lambda s: s.name)
def test_a_signal_to_the_parent_stops_the_child_first(tmp_path, sig):
    parent, child = start_parent(tmp_path)
    parent.send_signal(sig)
    _, err = parent.communicate(timeout=60)
    # The parent ends as that signal ends it (Ctrl-C: by KeyboardInterrupt), after the child.
    assert parent.returncode == -sig, err[-2000:]
    assert sig != signal.SIGINT or "KeyboardInterrupt" in err
    assert not alive(child)


def test_a_signal_the_parent_was_started_ignoring_stays_ignored(tmp_path):
    # As under nohup: a hangup stops neither the parent nor its LeRobot command.
    parent, child = start_parent(tmp_path, ignored=(signal.SIGHUP,))
    parent.send_signal(signal.SIGHUP)
    time.sleep(1.0)
    assert parent.poll() is None and alive(child)
    parent.send_signal(signal.SIGTERM)
    parent.communicate(timeout=60)
    assert parent.returncode == -signal.SIGTERM and not alive(child)


def test_the_recorder_leaves_a_signal_it_was_started_ignoring_ignored():
    previous = signal.signal(signal.SIGHUP, signal.SIG_IGN)  # as under nohup
    try:
        with StopOnSignals() as stop:
            assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
            assert signal.getsignal(signal.SIGTERM) == stop._handle
        assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGHUP, previous)
