"""The PIPER simulator as a LeRobot ``Robot``: what ``lerobot-record`` talks to.

Observation features: ``<joint>.pos`` (14 joint positions), ``<joint>.effort`` (14
actuator efforts) and one ``(H, W, 3)`` image per camera; action features:
``<joint>.pos`` (14 absolute joint targets), joints named as in
``lerobot_imagine.envs.JOINT_NAMES``.

Episodes: :meth:`PiperSim.reset` starts one with a given seed.  When an episode ends in
the simulator (success, severe failure or time-out) :attr:`episode_done` turns true and
:attr:`outcome` says how it ended; the next :meth:`get_observation` then starts the next
episode by itself, so LeRobot's time-based record loop keeps going.
"""

from __future__ import annotations

import logging

import numpy as np
from lerobot.robots import Robot

from lerobot_imagine.envs import JOINT_NAMES, PiperEnv

from .config_piper_sim import PiperSimConfig

logger = logging.getLogger(__name__)

#: Running simulations by robot id, so a teleoperator (the scripted expert) can reach
#: the simulation it drives.
RUNNING: dict[str, PiperSim] = {}


class DualPiperFeatures:
    """The features every dual-arm PIPER robot shares (``piper_sim`` and the real ``piper``),
    from its config's ``camera_names``, ``image_height`` and ``image_width``."""

    @property
    def observation_features(self) -> dict:
        features: dict = {f"{joint}.pos": float for joint in JOINT_NAMES}
        features.update({f"{joint}.effort": float for joint in JOINT_NAMES})
        for cam in self.config.camera_names:
            features[cam] = (self.config.image_height, self.config.image_width, 3)
        return features

    @property
    def action_features(self) -> dict:
        return {f"{joint}.pos": float for joint in JOINT_NAMES}


class PiperSim(DualPiperFeatures, Robot):
    config_class = PiperSimConfig
    name = "piper_sim"

    def __init__(self, config: PiperSimConfig):
        super().__init__(config)
        self.config = config
        self.cameras = {}  # no LeRobot camera objects: the simulator renders the images
        self.env: PiperEnv | None = None
        self.episode_index = -1
        self.episode_done = False
        self.outcome: dict = {}
        self._obs: dict | None = None
        self._steps = 0

    @property
    def is_connected(self) -> bool:
        return self.env is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def connect(self, calibrate: bool = True) -> None:
        if self.is_connected:
            raise RuntimeError(f"{self} is already connected.")
        self.env = PiperEnv(
            self.config.task,
            cameras=self.config.camera_names,
            observation_height=self.config.image_height,
            observation_width=self.config.image_width,
        )
        RUNNING[self.config.id] = self
        self.reset()

    def calibrate(self) -> None:
        """Nothing to calibrate in simulation."""

    def configure(self) -> None:
        """Nothing to configure in simulation."""

    @property
    def task_description(self) -> str:
        return self.env.task_description

    @property
    def max_episode_steps(self) -> int:
        return self.env.task.max_episode_steps

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode (``seed`` defaults to the config seed plus the episode index)."""
        self._require_connected()
        self.episode_index += 1
        seed = self.config.seed + self.episode_index if seed is None else seed
        self._obs, _ = self.env.reset(seed=seed)
        self.episode_seed = seed
        self.episode_done = False
        self.outcome = {"is_success": False, "is_severe_failure": False, "failure": ""}
        self._steps = 0

    def get_observation(self) -> dict:
        self._require_connected()
        if self.episode_done:
            self.reset()
        obs = {f"{joint}.pos": float(v) for joint, v in zip(JOINT_NAMES, self._obs["agent_pos"], strict=True)}
        obs.update({f"{joint}.effort": float(v) for joint, v in zip(JOINT_NAMES, self._obs["torque"], strict=True)})
        obs.update(self._obs.get("pixels", {}))
        return obs

    def send_action(self, action: dict) -> dict:
        """Step the simulator one control step; returns the targets actually applied.

        After the episode has ended, actions are not applied (the arms hold their last
        targets) until the next :meth:`get_observation` starts the next episode: a client
        that executes a queue of actions between observations (LeRobot's async robot
        client) must not step an episode that is over, nor start the next one with actions
        planned for the last one."""
        self._require_connected()
        missing = [f"{joint}.pos" for joint in JOINT_NAMES if f"{joint}.pos" not in action]
        if missing:
            raise ValueError(f"piper_sim action is missing {missing}; expected one target per joint.")
        if self.episode_done:
            return self._applied_targets()
        target = np.array([action[f"{joint}.pos"] for joint in JOINT_NAMES], dtype=np.float64)
        self._obs, _, terminated, _, info = self.env.step(target)
        self._steps += 1
        truncated = self._steps >= self.max_episode_steps
        if terminated or truncated:
            self.episode_done = True
            self.outcome = {k: info[k] for k in ("is_success", "is_severe_failure", "failure")}
            ended = "success" if info["is_success"] else (info["failure"] or "time-out")
            logger.info("piper_sim episode %d (seed %d) ended after %d steps: %s", self.episode_index,
                        self.episode_seed, self._steps, ended)
        return self._applied_targets()

    def _applied_targets(self) -> dict:
        # The simulator has clipped the targets to the joint ranges; ctrl holds what it applied.
        return {f"{joint}.pos": float(v) for joint, v in zip(JOINT_NAMES, self.env.data.ctrl, strict=True)}

    def disconnect(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None
        RUNNING.pop(self.config.id, None)

    def _require_connected(self) -> None:
        if self.env is None:
            raise RuntimeError(f"{self} is not connected; call connect() first.")
