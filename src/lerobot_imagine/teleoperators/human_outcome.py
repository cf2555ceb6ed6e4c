"""A person's verdict on a real-robot episode, from the keyboard.

On the real PIPER nothing measures success: the operator watches and presses a key, and
that key ends the episode where the simulator's task check used to.

| key | outcome | what the RL side makes of it |
|---|---|---|
| ``s`` | ``success`` | success reward, terminal |
| ``f`` | ``failure`` | the episode ends unsuccessful (as a time-out would) |
| ``x`` | ``severe`` | severe failure: the absorbing −50 of the paper |

Where the keys come from (``source``):

- ``terminal``: type the letter and Enter in the terminal that runs the command (works
  over SSH);
- ``keyboard``: a single key press anywhere on the desktop (pynput; needs a desktop session);
- ``none``: only :meth:`HumanOutcome.press` (scripts, tests, another input device).
"""

from __future__ import annotations

import sys
import threading

OUTCOME_KEYS = {"s": "success", "f": "failure", "x": "severe"}
SOURCES = ("terminal", "keyboard", "none")


class HumanOutcome:
    """The latest outcome key pressed and not yet taken."""

    def __init__(self, source: str = "terminal"):
        if source not in SOURCES:
            raise ValueError(f"The outcome keys' source must be one of {SOURCES}, got {source!r}.")
        self.source = source
        self._pending: str | None = None
        self._lock = threading.Lock()
        self._listener = None

    def start(self) -> None:
        """Start listening (a no-op when already listening or with ``source="none"``)."""
        if self._listener is not None or self.source == "none":
            return
        if self.source == "terminal":
            print("Outcome keys: type s (success), f (failure) or x (severe failure), then Enter.", flush=True)
            self._listener = threading.Thread(target=self._read_terminal, name="outcome-keys", daemon=True)
            self._listener.start()
            return
        try:
            from pynput import keyboard
        except Exception as exc:  # no desktop session, or pynput missing
            raise RuntimeError(
                f"The outcome keys' source 'keyboard' reads the desktop keyboard through pynput, which could not "
                f"start ({exc}). Install it with `pip install -e \".[teleop]\"` and run in a desktop session, or use "
                f"the source 'terminal' (type the key and Enter)."
            ) from exc
        self._listener = keyboard.Listener(on_press=lambda key: self.press(getattr(key, "char", None) or ""))
        self._listener.start()

    def stop(self) -> None:
        if self.source == "keyboard" and self._listener is not None:
            self._listener.stop()
        self._listener = None  # a terminal reader blocked on input ends with the process

    def press(self, key: str) -> None:
        """Record the outcome of ``key`` (other keys are ignored)."""
        if key in OUTCOME_KEYS:
            with self._lock:
                self._pending = OUTCOME_KEYS[key]

    def take(self) -> str | None:
        """The outcome pressed since the last call (``success``, ``failure``, ``severe``), or None."""
        with self._lock:
            outcome, self._pending = self._pending, None
        return outcome

    def clear(self) -> None:
        """Forget a key pressed between episodes."""
        self.take()

    def _read_terminal(self) -> None:
        for line in sys.stdin:
            self.press(line.strip().lower()[:1])
