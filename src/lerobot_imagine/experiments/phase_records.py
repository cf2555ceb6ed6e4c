"""One JSON record per finished phase of a long experiment, so that a run killed at any
point continues where it stopped and a later run only adds what is missing.

A phase is named by a path-like id (``PressButton/rl/imagine_rl/seed0``) and stored at
``<results_dir>/phases/<id>.json``::

    {"phase": id, "settings": {...what decides its outcome...}, "results": {...},
     "wall_min": 12.3, "calls": 2, "finished": "2026-12-16T22:10:00+00:00",
     "commit": {"id": "a21a795...", "dirty": false}, "machine": {...}}

It is written once, atomically, after the phase's work is done: a phase killed half-way
has no record and runs again (its commands continue their own partial output).  Its time
so far is kept meanwhile in ``<id>.unfinished`` (rewritten every half minute, so even a
SIGKILL loses at most that), and ``wall_min`` is the sum over all the ``calls`` that
worked on the phase.  A record whose settings differ from the ones asked for now is
refused by name rather than reused.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path

import torch

PHASES = "phases"
#: How often a running phase's time so far is written down.
HEARTBEAT_SECONDS = 30.0
#: The repository the installed project runs from (an editable install), for the commit id.
SOURCE_ROOT = Path(__file__).resolve().parents[3]


def commit() -> dict:
    """The git commit the code runs from, and whether the work tree differs from it
    (``{"id": "unknown"}`` outside a git checkout)."""
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(SOURCE_ROOT), *args], capture_output=True, text=True,
                              check=True, timeout=30).stdout.strip()

    try:
        return {"id": git("rev-parse", "HEAD"), "dirty": bool(git("status", "--porcelain", "--untracked-files=no"))}
    except (OSError, subprocess.SubprocessError):
        return {"id": "unknown"}


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> dict:
    """What a phase ran on: CPU model and cores, torch's threads, the GPU if any, and the
    load average when it ended (timings beside other work are not comparable)."""
    return {"cpu": cpu_model(), "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
            "load_1min": round(os.getloadavg()[0], 2), "python": platform.python_version(),
            "torch": torch.__version__}


def stored(value):
    """``value`` as a record keeps it (tuples as lists, paths and other objects as strings)."""
    return json.loads(json.dumps(value, default=str))


class PhaseRecords:
    """The records under ``<results_dir>/phases``."""

    def __init__(self, results_dir: Path):
        self.root = Path(results_dir) / PHASES

    def path(self, phase: str) -> Path:
        return self.root / f"{phase}.json"

    def unfinished_path(self, phase: str) -> Path:
        return self.root / f"{phase}.unfinished"

    def get(self, phase: str) -> dict | None:
        path = self.path(phase)
        return json.loads(path.read_text()) if path.is_file() else None

    def all(self) -> list[dict]:
        """Every record, in id order."""
        return [json.loads(p.read_text()) for p in sorted(self.root.rglob("*.json"))] if self.root.is_dir() else []

    def check_settings(self, phase: str, settings: dict) -> dict | None:
        """The phase's record if it was made with ``settings``; None if there is none; an
        error naming every difference otherwise."""
        record = self.get(phase)
        if record is None:
            return None
        wanted = stored(settings)
        if record["settings"] != wanted:
            keys = sorted(set(record["settings"]) | set(wanted))
            differences = [f"{k}: recorded {record['settings'].get(k)!r}, asked {wanted.get(k)!r}"
                           for k in keys if record["settings"].get(k) != wanted.get(k)]
            raise ValueError(f"The phase {phase} was finished with other settings ({'; '.join(differences)}); its "
                             f"record is {self.path(phase)}. Use another results_dir for other settings, or delete "
                             f"that record (and what the phase wrote) to run it again.")
        return record

    def run(self, phase: str, settings: dict, work: Callable[[], dict]) -> tuple[dict, bool]:
        """The phase's record, after running ``work()`` (which returns the results) if it has
        none; also whether it ran now."""
        record = self.check_settings(phase, settings)
        if record is not None:
            return record, False
        unfinished = self.unfinished_path(phase)
        earlier = json.loads(unfinished.read_text()) if unfinished.is_file() else {"wall_min": 0.0, "calls": 0}
        start = time.perf_counter()

        def so_far() -> dict:
            return {"wall_min": round(earlier["wall_min"] + (time.perf_counter() - start) / 60, 2),
                    "calls": earlier["calls"] + 1}

        stop = threading.Event()

        def keep_time() -> None:
            while True:
                _write_atomically(unfinished, so_far())
                if stop.wait(HEARTBEAT_SECONDS):
                    return

        heartbeat = threading.Thread(target=keep_time, name=f"time of {phase}", daemon=True)
        heartbeat.start()
        try:
            results = work()
        finally:
            stop.set()
            heartbeat.join()
            _write_atomically(unfinished, so_far())  # a call that failed or was stopped: its whole time
        record = {"phase": phase, "settings": stored(settings), "results": stored(results), **so_far(),
                  "finished": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
                  "commit": commit(), "machine": machine()}
        _write_atomically(self.path(phase), record)
        unfinished.unlink()
        return record, True


def _write_atomically(path: Path, value: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    partial.write_text(json.dumps(value, indent=1) + "\n")
    os.replace(partial, path)
