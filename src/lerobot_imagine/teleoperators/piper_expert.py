"""The scripted expert as a LeRobot ``Teleoperator``.

It drives the ``piper_sim`` robot whose id it is configured with, reading the
simulation's privileged state the way the expert does in the gym env, and starts a new
plan whenever the robot starts a new episode, as the configured operator profile (drawn
from the episode's seed).  Its action is the same 14 joint targets a
human teleoperator sends.
"""

from __future__ import annotations

from lerobot_imagine.robots.piper_sim import RUNNING

from .config_piper_expert import PiperExpertConfig
from .joint_teleoperator import PiperJointTeleoperator


class PiperExpert(PiperJointTeleoperator):
    config_class = PiperExpertConfig
    name = "piper_expert"

    def __init__(self, config: PiperExpertConfig):
        super().__init__(config)
        self._episode = None
        self._expert = None

    def connect(self, calibrate: bool = True) -> None:
        # The robot may connect after the teleoperator (lerobot-record does so); the
        # simulation is looked up at the first action.
        self._connected = True

    def get_action(self) -> dict:
        sim = RUNNING.get(self.config.robot_id)
        if sim is None:
            raise RuntimeError(
                f"piper_expert drives a connected piper_sim robot with id {self.config.robot_id!r}, and none is "
                f"connected (running: {sorted(RUNNING)}). Use --robot.type=piper_sim and matching ids."
            )
        if self._episode != (id(sim), sim.episode_index):
            self._episode = (id(sim), sim.episode_index)
            self._expert = sim.env.make_expert(expert_noise=self.config.noise, seed=sim.episode_seed,
                                               operator=self.config.operator, **self.config.expert_options())
        return self.as_action(self._expert())

    def disconnect(self) -> None:
        self._connected = False
        self._expert = None
