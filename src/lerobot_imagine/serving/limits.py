"""What one client may make the policy server hold or do: the size of a chunked upload, the rate
of observations.

LeRobot's ``receive_bytes_in_chunks`` reassembles an observation stream into memory with no bound;
:func:`receive_chunks` is the same protocol (``TRANSFER_BEGIN`` / ``MIDDLE`` / ``END`` messages,
the first ``END`` closes the upload) that stops reading the moment the upload passes its cap.
:class:`RateLimit` is a token bucket: ``rate`` observations a second, up to one second's worth in
a burst.
"""

import threading
import time

from lerobot.transport import services_pb2

from lerobot_imagine.serving.wire import WireError

TransferState = services_pb2.TransferState


class LimitExceeded(Exception):
    """A client asked for more than the server's limits allow."""


def receive_chunks(messages, max_bytes: int, stopping: threading.Event | None = None) -> bytes | None:
    """The bytes of one chunked upload; ``None`` if ``stopping`` was set while reading.  Raises
    :class:`LimitExceeded` past ``max_bytes``, :class:`WireError` for an upload that ends before
    its last chunk or a transfer state the protocol does not have."""
    parts, size = [], 0
    for message in messages:
        if stopping is not None and stopping.is_set():
            return None
        if message.transfer_state == TransferState.TRANSFER_BEGIN:
            parts, size = [], 0
        elif message.transfer_state not in (TransferState.TRANSFER_MIDDLE, TransferState.TRANSFER_END):
            raise WireError(f"An upload chunk has transfer state {message.transfer_state}, not one of "
                            f"TRANSFER_BEGIN, TRANSFER_MIDDLE, TRANSFER_END; nothing was queued.")
        size += len(message.data)
        if size > max_bytes:
            raise LimitExceeded(f"The upload passed {max_bytes} bytes (--max_observation_bytes) and was dropped.")
        parts.append(message.data)
        if message.transfer_state == TransferState.TRANSFER_END:
            return b"".join(parts)
    raise WireError("The observation upload ended before its last chunk; nothing was queued.")


class RateLimit:
    """At most ``rate`` events a second on average, ``max(1, rate)`` at once."""

    def __init__(self, rate: float):
        self.rate, self.burst = rate, max(1.0, rate)
        self._tokens, self._last = self.burst, time.monotonic()
        self._lock = threading.Lock()

    def take(self) -> bool:
        """Whether one more event fits now (and count it if so)."""
        with self._lock:
            now = time.monotonic()
            self._tokens = min(self.burst, self._tokens + (now - self._last) * self.rate)
            self._last = now
            if self._tokens < 1:
                return False
            self._tokens -= 1
            return True
