"""The scripted expert as a LeRobot ``Teleoperator``.

It drives the ``piper_sim`` robot whose id it is configured with, reading the
simulation's privileged state the way the expert does in the gym env, and starts a new
plan whenever the robot starts a new episode.  Its action is the same 14 joint targets a
human teleoperator sends.
"""

from __future__ import annotations

from lerobot.teleoperators import Teleoperator

from lerobot_imagine.envs import JOINT_NAMES
from lerobot_imagine.robots.piper_sim import RUNNING

from .config_piper_expert import PiperExpertConfig


class PiperExpert(Teleoperator):
    config_class = PiperExpertConfig
    name = "piper_expert"

    def __init__(self, config: PiperExpertConfig):
        super().__init__(config)
        self.config = config
        self._connected = False
        self._episode = None
        self._expert = None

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

    def connect(self, calibrate: bool = True) -> None:
        # The robot may connect after the teleoperator (lerobot-record does so); the
        # simulation is looked up at the first action.
        self._connected = True

    def calibrate(self) -> None:
        """Nothing to calibrate."""

    def configure(self) -> None:
        """Nothing to configure."""

    def get_action(self) -> dict:
        sim = RUNNING.get(self.config.robot_id)
        if sim is None:
            raise RuntimeError(
                f"piper_expert drives a connected piper_sim robot with id {self.config.robot_id!r}, and none is "
                f"connected (running: {sorted(RUNNING)}). Use --robot.type=piper_sim and matching ids."
            )
        if self._episode != (id(sim), sim.episode_index):
            self._episode = (id(sim), sim.episode_index)
            self._expert = sim.env.make_expert(noise=self.config.noise, seed=sim.episode_seed)
        targets = self._expert()
        return {f"{joint}.pos": float(v) for joint, v in zip(JOINT_NAMES, targets, strict=True)}

    def send_feedback(self, feedback: dict) -> None:
        """The expert needs no feedback: it reads the simulation directly."""

    def disconnect(self) -> None:
        self._connected = False
        self._expert = None
