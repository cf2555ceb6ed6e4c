"""Rewards per VLA query (paper, "Implementation Details")."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class QueryRewards:
    """−1 per non-terminal query, +5 on success, −1 on an ordinary truncation (time-out,
    which still bootstraps), −50 on a severe failure (absorbing)."""

    step: float = -1.0
    success: float = 5.0
    truncation: float = -1.0
    severe_failure: float = -50.0

    def __call__(self, success: bool, severe_failure: bool, truncated: bool) -> tuple[float, bool]:
        """The query's reward and whether it ends the episode in an absorbing state."""
        if severe_failure:
            return self.severe_failure, True
        if success:
            return self.success, True
        if truncated:
            return self.truncation, False
        return self.step, False
