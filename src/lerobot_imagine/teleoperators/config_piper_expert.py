"""Configuration of the scripted-expert teleoperator (LeRobot teleoperator type ``piper_expert``)."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.teleoperators import TeleoperatorConfig

from lerobot_imagine.envs.operators import DEFAULT_OPERATOR, check_operator
from lerobot_imagine.envs.tasks.press_button import check_press_depth_mm


@TeleoperatorConfig.register_subclass("piper_expert")
@dataclass
class PiperExpertConfig(TeleoperatorConfig):
    """The task's scripted expert, acting as a teleoperator of a ``piper_sim`` robot.

    Unattended demonstrations are recorded through exactly the path human ones take:
    ``lerobot-record --robot.type=piper_sim --teleop.type=piper_expert ...``.

    Fields a user changes:
        operator: the operator profile the expert acts as (``scripted``, ``better``, ``okay``,
            ``worse``; see ``lerobot_imagine.envs.operators``): how its approach, pace, aim,
            depth, corrections and order of arms differ from episode to episode.  The
            default, ``scripted``, is the expert itself.
        noise: the expert's noise knob (0: clean; about 1: fails often).
        robot_id: id of the ``piper_sim`` robot to drive (its ``--robot.id``).
        press_depth_mm: PressButton only: each press goes a depth drawn uniformly from
            ``[lo, hi]`` mm into its button (``None``: the clean expert's 10.5 mm).  A range
            reaching below about 10 mm records presses that do not latch, as an operator
            who sometimes presses too lightly does.  Replaces the operator's own press depth.
    """

    operator: str = DEFAULT_OPERATOR
    noise: float = 0.0
    robot_id: str = "piper_sim"
    press_depth_mm: list[float] | None = None

    def __post_init__(self):
        check_operator(self.operator, "--teleop.operator")
        if not self.noise >= 0:
            raise ValueError(f"--teleop.noise is the expert's noise scale and must be >= 0, got {self.noise}.")
        if self.press_depth_mm is not None:
            check_press_depth_mm(self.press_depth_mm)

    def expert_options(self) -> dict:
        """The task options the expert is made with (only those that are set)."""
        return {} if self.press_depth_mm is None else {"press_depth_mm": tuple(self.press_depth_mm)}
