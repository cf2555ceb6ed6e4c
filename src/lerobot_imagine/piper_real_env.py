"""The real dual-arm PIPER as a gymnasium environment, with a person's verdict as the
outcome, and as LeRobot env type ``piper_real`` (for ``lerobot-eval``).

:class:`PiperRobotEnv` has the observation and action spaces of the simulator's
``PiperEnv`` (``pixels`` / ``agent_pos`` / ``torque``; 14 absolute joint targets), so
the RL collection code and ``lerobot-eval`` run on it unchanged.  Where the simulator's
task check decided, the operator does (:mod:`lerobot_imagine.teleoperators.human_outcome`):

| what happened | ``info`` | step result |
|---|---|---|
| ``s`` pressed | ``is_success`` | terminated |
| ``x`` pressed, or the effort stop fired | ``is_severe_failure`` (``failure`` says why) | terminated |
| ``f`` pressed | neither | truncated (like a time-out: no absorbing penalty) |
| time-out (the task's length, or ``episode_length``) | neither | truncated |

A dropped bus raises :class:`~lerobot_imagine.robots.piper.PiperFeedbackLost` out of
``step``: the episode is not valid and the collector must not store it.  Steps keep the
control rate (30 Hz) however fast the policy answers.

``lerobot-eval --env.type=piper_real --env.robot.can_interface=virtual --policy.path=...
--eval.batch_size=1`` evaluates a trained policy on the (emulated or real) robot.

It sits above both the robot and the teleoperators (it wraps a ``piper`` robot and reads a
person's outcome keys), so neither of those packages imports it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import gymnasium as gym
import numpy as np
from lerobot.envs.configs import EnvConfig

from lerobot_imagine.envs import JOINT_NAMES, PiperEnvConfig
from lerobot_imagine.envs.scene import CONTROL_HZ
from lerobot_imagine.robots.config_piper import PiperConfig
from lerobot_imagine.robots.piper import Piper, joint_limits
from lerobot_imagine.teleoperators.human_outcome import SOURCES as OUTCOME_SOURCES
from lerobot_imagine.teleoperators.human_outcome import HumanOutcome


class PiperRobotEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(self, robot: Piper, outcome: HumanOutcome):
        """``robot`` (connected at the first reset if it is not) acts; ``outcome`` gives the
        person's verdict."""
        super().__init__()
        self.robot = robot
        self.outcome = outcome
        self.cameras = tuple(robot.config.camera_names)
        self.task_description = robot.task_description
        self.render_mode = "rgb_array"
        low, high = joint_limits()
        self.action_space = gym.spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
        shape = (robot.config.image_height, robot.config.image_width, 3)
        self.observation_space = gym.spaces.Dict({
            "pixels": gym.spaces.Dict({cam: gym.spaces.Box(0, 255, shape, dtype=np.uint8) for cam in self.cameras}),
            "agent_pos": self.action_space,
            "torque": gym.spaces.Box(-np.inf, np.inf, (len(JOINT_NAMES),), dtype=np.float32),
        })
        self._last: dict | None = None
        self._next_step = 0.0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if not self.robot.is_connected:
            self.outcome.start()
            self.robot.connect()
        self.robot.reset(seed=seed)
        self.outcome.clear()
        self._next_step = time.perf_counter()
        return self._observe(), self._info()

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (len(JOINT_NAMES),):
            raise ValueError(f"PIPER action must have shape ({len(JOINT_NAMES)},) (joint targets {list(JOINT_NAMES)}), "
                             f"got shape {action.shape}.")
        self.robot.send_action({f"{joint}.pos": float(v) for joint, v in zip(JOINT_NAMES, action, strict=True)})
        # The arm moves in real time: one control step lasts 1/30 s, as in the recorded data.
        self._next_step += 1.0 / CONTROL_HZ
        time.sleep(max(0.0, self._next_step - time.perf_counter()))
        self._next_step = max(self._next_step, time.perf_counter())
        observation = self._observe()
        marked = self.outcome.take()
        if marked is not None:
            self.robot.end_episode(marked)
        info = self._info()
        terminated = info["is_success"] or info["is_severe_failure"]
        truncated = self.robot.episode_done and not terminated
        return observation, float(info["is_success"]), terminated, truncated, info

    def render(self):
        return None if self._last is None else self._last["pixels"]["top"]

    def close(self):
        self.outcome.stop()
        if self.robot.is_connected:
            self.robot.disconnect()

    def _observe(self) -> dict:
        reading = self.robot.get_observation()
        self._last = {
            "pixels": {cam: reading[cam] for cam in self.cameras},
            "agent_pos": np.array([reading[f"{joint}.pos"] for joint in JOINT_NAMES], dtype=np.float32),
            "torque": np.array([reading[f"{joint}.effort"] for joint in JOINT_NAMES], dtype=np.float32),
        }
        return self._last

    def _info(self) -> dict:
        return {**self.robot.outcome, "task": self.robot.config.task}


def make_robot_env(robot: PiperConfig, image_size: int | None = None, outcome_keys: str = "terminal",
                   episode_length: int | None = None) -> gym.Env:
    """A :class:`PiperRobotEnv` for ``robot`` (square ``image_size`` images when given),
    with the outcome keys from ``outcome_keys`` (``terminal``, ``keyboard``, ``none``),
    timed out after ``episode_length`` control steps (default: the task's own length)."""
    if image_size is not None:
        robot = replace(robot, image_height=image_size, image_width=image_size)
    env = PiperRobotEnv(Piper(robot), HumanOutcome(outcome_keys))
    steps = episode_length or env.robot.max_episode_steps
    return gym.wrappers.TimeLimit(env, max_episode_steps=steps)


@EnvConfig.register_subclass("piper_real")
@dataclass
class PiperRealEnvConfig(PiperEnvConfig):
    """The real (or emulated) dual-arm PIPER as a LeRobot environment, with the operator's
    success / failure keys as the outcome.

    Fields (besides ``piper``'s ``task``, ``cameras``, ``observation_height`` /
    ``observation_width`` and ``episode_length``, which the robot takes over):
        robot: the ``piper`` robot (``--env.robot.left_can=...``, ``--env.robot.cameras=...``,
            ``--env.robot.can_interface=virtual`` for the emulator).
        outcome_keys: ``terminal`` (type s / f / x and Enter), ``keyboard`` (desktop key
            press, pynput) or ``none`` (no person: every episode times out).

    One robot, one environment: evaluate with ``--eval.batch_size=1``.
    """

    robot: PiperConfig = field(default_factory=PiperConfig)
    outcome_keys: str = "terminal"

    def __post_init__(self):
        super().__post_init__()
        if self.outcome_keys not in OUTCOME_SOURCES:
            raise ValueError(f"--env.outcome_keys must be one of {OUTCOME_SOURCES}, got {self.outcome_keys!r}.")
        task = str(self.task).removesuffix("-v0")
        if self.robot.task != task:
            self.robot = replace(self.robot, task=task)

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        if n_envs != 1:
            raise ValueError(f"env type piper_real drives one robot; use --eval.batch_size=1 (got {n_envs} envs).")
        robot = replace(self.robot, image_height=self.observation_height, image_width=self.observation_width)
        env = gym.vector.SyncVectorEnv(
            [lambda: make_robot_env(robot, outcome_keys=self.outcome_keys, episode_length=self.episode_length)],
            autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
        )
        return {self.type: {0: env}}
