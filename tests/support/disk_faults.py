"""A full disk for the tests: every file opened for writing under a folder fails with ENOSPC."""

import builtins
import errno
import io
import os


def fill_disk(monkeypatch, marker: str) -> None:
    """Until ``monkeypatch.undo()``, opening for writing any path containing ``marker``
    raises ``OSError(ENOSPC)`` (the image writer's PNGs, LeRobot's JSON files)."""
    real_open = builtins.open

    def full(file, mode="r", *args, **kwargs):
        if any(c in mode for c in "wax+") and marker in str(file):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(file))
        return real_open(file, mode, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", full)
    monkeypatch.setattr(io, "open", full)


def message_of_write_on_full_disk(monkeypatch, marker: str, write, error: type[Exception] = OSError) -> str:
    """Run ``write()`` with the disk full under ``marker``; the message of the ``error`` it raises."""
    fill_disk(monkeypatch, marker)
    try:
        write()
    except error as exc:
        return str(exc)
    finally:
        monkeypatch.undo()
    raise AssertionError(f"{write} wrote on a full disk without raising {error.__name__}")
