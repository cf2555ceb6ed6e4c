"""Configuration of the PIPER leader arms (LeRobot teleoperator type ``piper_leader``)."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.teleoperators import TeleoperatorConfig

from .human_outcome import SOURCES as OUTCOME_SOURCES

EMULATED_MOTIONS = ("hold", "expert")


@TeleoperatorConfig.register_subclass("piper_leader")
@dataclass
class PiperLeaderConfig(TeleoperatorConfig):
    """Two PIPER leader (teaching-input) arms, read through ``piper_sdk``, each driving the
    follower on its side joint to joint; plus the operator's success / failure keys
    (``s`` / ``f`` / ``x``, see :mod:`lerobot_imagine.teleoperators.human_outcome`).

    Fields:
        left_can / right_can: CAN interface of the left / right leader arm.
        can_interface: python-can interface (``socketcan``; ``virtual`` starts emulated
            leader arms in this process).
        feedback_timeout_s: a leader whose frames are older than this raises
            ``PiperFeedbackLost`` (the recorder then drops the episode in progress).
        connect_timeout_s: how long connecting waits for the leaders' first frames.
        outcome_keys: where the outcome keys come from: ``terminal`` (type the key and
            Enter), ``keyboard`` (desktop key press, pynput) or ``none`` (only from code,
            ``teleop.human_outcome.press("s")``).
        emulated_motion: with ``can_interface=virtual``: ``hold`` (the leaders rest in the
            home pose; move them from code through ``teleop.emulators``) or ``expert`` (they
            move as the task's scripted expert on the emulated ``piper`` robot ``robot_id``,
            an emulated operator).
        robot_id: id of the emulated ``piper`` robot the ``expert`` motion watches.
        emulated_feedback_hz: the emulated leaders' frame rate.
    """

    left_can: str = "can_leader_left"
    right_can: str = "can_leader_right"
    can_interface: str = "socketcan"
    feedback_timeout_s: float = 0.1
    connect_timeout_s: float = 3.0
    outcome_keys: str = "terminal"
    emulated_motion: str = "hold"
    robot_id: str = "piper"
    emulated_feedback_hz: float = 100.0

    def __post_init__(self):
        if self.left_can == self.right_can:
            raise ValueError(f"--teleop.left_can and --teleop.right_can must be two interfaces, both are "
                             f"{self.left_can!r}.")
        if self.outcome_keys not in OUTCOME_SOURCES:
            raise ValueError(f"--teleop.outcome_keys must be one of {OUTCOME_SOURCES}, got {self.outcome_keys!r}.")
        if self.emulated_motion not in EMULATED_MOTIONS:
            raise ValueError(f"--teleop.emulated_motion must be one of {EMULATED_MOTIONS}, got {self.emulated_motion!r}.")
        for name in ("feedback_timeout_s", "connect_timeout_s", "emulated_feedback_hz"):
            if not getattr(self, name) > 0:
                raise ValueError(f"--teleop.{name} must be > 0, got {getattr(self, name)}.")

    @property
    def channels(self) -> dict[str, str]:
        return {"left": self.left_can, "right": self.right_can}
