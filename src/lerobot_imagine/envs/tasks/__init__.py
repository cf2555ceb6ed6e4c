"""The four contact-rich dual-arm tasks of the paper, one module each."""

from __future__ import annotations

from .base import Task
from .peg_in_hole import PegInHole
from .press_button import PressButton
from .socket_plug_in import SocketPlugIn
from .usb_plug_in import USBPlugIn

#: In the paper's order.
TASKS: dict[str, type[Task]] = {cls.name: cls for cls in (SocketPlugIn, PressButton, USBPlugIn, PegInHole)}


def make_task(name: str) -> Task:
    """A fresh task by name; ``-v0`` suffixes are accepted (``PressButton-v0``)."""
    key = name.removesuffix("-v0")
    if key not in TASKS:
        raise ValueError(f"Unknown PIPER task {name!r}; choose one of {sorted(TASKS)} (optionally with '-v0').")
    return TASKS[key]()
