"""Which terminal signals a long-running command takes over."""

from __future__ import annotations

import signal
from collections.abc import Iterable


def not_ignored(signals: Iterable[int]) -> tuple[int, ...]:
    """Those of ``signals`` this process was not started ignoring.  ``nohup`` starts a command
    ignoring SIGHUP and a shell's background job ignoring SIGINT; a command that installs its
    handlers only for the others keeps running through them, as whoever started it asked."""
    return tuple(sig for sig in signals if signal.getsignal(sig) is not signal.SIG_IGN)
