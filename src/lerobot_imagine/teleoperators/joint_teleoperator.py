"""What the PIPER teleoperators share: 14 joint-target actions, no feedback, nothing to calibrate."""

from __future__ import annotations

from lerobot.teleoperators import Teleoperator

from lerobot_imagine.envs import JOINT_NAMES


class PiperJointTeleoperator(Teleoperator):
    """Base of teleoperators whose action is the dual-arm PIPER's 14 ``<joint>.pos`` targets."""

    def __init__(self, config):
        super().__init__(config)
        self.config = config
        self._connected = False

    @property
    def action_features(self) -> dict:
        return {f"{joint}.pos": float for joint in JOINT_NAMES}

    @property
    def feedback_features(self) -> dict:
        return {}

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        """Nothing to calibrate."""

    def configure(self) -> None:
        """Nothing to configure."""

    def send_feedback(self, feedback: dict) -> None:
        """No feedback is used."""

    @staticmethod
    def as_action(targets) -> dict:
        return {f"{joint}.pos": float(v) for joint, v in zip(JOINT_NAMES, targets, strict=True)}
