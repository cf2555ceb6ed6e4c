"""Two PIPER leader arms as a LeRobot ``Teleoperator`` (type ``piper_leader``).

A leader arm in teaching-input (linkage) mode sends its joint and gripper positions as
joint-control frames (0x155-0x157, 0x159); ``piper_sdk`` decodes them
(``GetArmJointCtrl`` / ``GetArmGripperCtrl``) and this teleoperator passes them on
joint to joint: leader ``left`` drives follower ``left``, in the sim's units (rad, m per
finger).  Both pairs must share the zero pose (docs/real-piper.md: zero pose).

The operator ends an episode with a key (:attr:`PiperLeader.human_outcome`, a
:class:`~lerobot_imagine.teleoperators.human_outcome.HumanOutcome`); the recorder and the
real-robot RL env take it from there.
"""

from __future__ import annotations

import time

import numpy as np

from lerobot_imagine.robots.piper import PiperFeedbackLost, close_arm, open_arm, wait_until
from lerobot_imagine.robots.piper_protocol import millidegrees_to_rad, stroke_to_gripper

from .config_piper_leader import PiperLeaderConfig
from .human_outcome import HumanOutcome
from .joint_teleoperator import PiperJointTeleoperator


class PiperLeader(PiperJointTeleoperator):
    config_class = PiperLeaderConfig
    name = "piper_leader"

    def __init__(self, config: PiperLeaderConfig):
        super().__init__(config)
        self.human_outcome = HumanOutcome(config.outcome_keys)
        self.arms: dict = {}
        #: The emulated leader arms by side (``can_interface=virtual`` only).
        self.emulators: dict = {}

    def connect(self, calibrate: bool = True) -> None:
        if self.config.can_interface == "virtual":
            from lerobot_imagine.robots.piper_emulator import PiperLeaderEmulator

            robot_id = self.config.robot_id if self.config.emulated_motion == "expert" else None
            for side, channel in self.config.channels.items():
                self.emulators[side] = PiperLeaderEmulator(channel, side, robot_id, self.config.emulated_feedback_hz)
                self.emulators[side].start()
        try:
            for side, channel in self.config.channels.items():
                self.arms[side] = open_arm(channel, self.config.can_interface)
            wait_until(lambda: all(self._ages() < self.config.feedback_timeout_s), self.config.connect_timeout_s,
                       lambda: f"No frames from the PIPER leader arm(s) on CAN {self._silent()} within "
                       f"{self.config.connect_timeout_s} s. Is each leader powered, set as teaching-input arm "
                       f"(piper_sdk MasterSlaveConfig(0xFA, 0, 0, 0)) and its interface up at 1 Mbit/s?")
            self.human_outcome.start()
        except BaseException:
            self.disconnect()
            raise
        self._connected = True

    def get_action(self) -> dict:
        for side, age in zip(self.arms, self._ages(), strict=True):
            if age > self.config.feedback_timeout_s:
                raise PiperFeedbackLost(
                    f"No frames from the {side} PIPER leader on CAN {self.config.channels[side]!r} for {age:.2f} s "
                    f"(limit {self.config.feedback_timeout_s} s, --teleop.feedback_timeout_s). Check its power and "
                    f"CAN cable."
                )
        targets = []
        for arm in self.arms.values():
            joints = arm.GetArmJointCtrl().joint_ctrl
            targets.extend(millidegrees_to_rad([joints.joint_1, joints.joint_2, joints.joint_3, joints.joint_4,
                                                 joints.joint_5, joints.joint_6]))
            targets.append(stroke_to_gripper(arm.GetArmGripperCtrl().gripper_ctrl.grippers_angle))
        return self.as_action(targets)

    def disconnect(self) -> None:
        self.human_outcome.stop()
        for side, arm in self.arms.items():
            close_arm(self.config.channels[side], arm)
        self.arms = {}
        for emulator in self.emulators.values():
            emulator.stop()
        self._connected = False

    def _silent(self) -> list[str]:
        return [self.config.channels[side] for side, age in zip(self.arms, self._ages(), strict=True)
                if age >= self.config.feedback_timeout_s]

    def _ages(self) -> np.ndarray:
        now = time.time()
        return np.array([now - min(arm.GetArmJointCtrl().time_stamp, arm.GetArmGripperCtrl().time_stamp)
                         for arm in self.arms.values()])

