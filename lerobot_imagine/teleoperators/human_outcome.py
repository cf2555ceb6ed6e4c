"""A person's verdict on a real-robot episode, from the keyboard.

On the real PIPER nothing measures success: the operator watches and presses a key, and
that key ends the episode where the simulator's task check used to.

| key | outcome | what the RL side makes of it |
|---|---|---|
| ``s`` | ``success`` | success reward, terminal |
| ``f`` | ``failure`` | the episode ends unsuccessful (as a time-out would) |
| ``x`` | ``severe`` | severe failure: the absorbing −50 of the paper |

Keys come from the desktop keyboard through pynput (``listen=True``) or from
:meth:`HumanOutcome.press` (scripts, tests, another input device).
"""

from __future__ import annotations

import threading

OUTCOME_KEYS = {"s": "success", "f": "failure", "x": "severe"}


class HumanOutcome:
    """The latest outcome key pressed and not yet taken."""

    def __init__(self, listen: bool = False):
        self.listen = listen
        self._pending: str | None = None
        self._lock = threading.Lock()
        self._listener = None

    def start(self) -> None:
        if not self.listen:
            return
        try:
            from pynput import keyboard
        except Exception as exc:  # no desktop session, or pynput missing
            raise RuntimeError(
                f"The success / failure keys are read from the desktop keyboard through pynput, which could not "
                f"start ({exc}). Install it with `pip install -e \".[teleop]\"` and run in a desktop session, or set "
                f"listen to false and send outcomes from code."
            ) from exc
        self._listener = keyboard.Listener(on_press=lambda key: self.press(getattr(key, "char", None) or ""))
        self._listener.start()

    def stop(self) -> None:
        if self._listener is not None:
            self._listener.stop()
            self._listener = None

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
