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

    def check_severe_failure_is_worst(self, chunk_discount: float) -> None:
        """Refuse constants under which a severe failure is not the worst outcome: a state
        that never ends (time-outs bootstrap) is worth step / (1 − γ^{H_q}), so with the paper's
        −1 per query and γ = 0.999 per step it is worth about −100, below the −50 of knocking
        the object off the table, and a critic would learn to prefer that."""
        never_ending = min(self.step, self.truncation) / (1.0 - chunk_discount)
        if self.severe_failure >= never_ending:
            raise ValueError(
                f"rewards.severe_failure={self.severe_failure} is not the worst outcome: a state that never ends is "
                f"worth {never_ending:.1f} (step reward {self.step} / (1 − {chunk_discount:.4f}), the discount per "
                f"query); lower rewards.severe_failure below {never_ending:.1f} or the policy's discount per control "
                f"step (0.997 makes it −33.8).")
