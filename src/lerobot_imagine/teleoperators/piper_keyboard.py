"""Keyboard end-effector teleoperation of the dual-arm PIPER, through IK.

The teleoperator keeps a commanded tool pose per arm (position, yaw, gripper opening),
moves the active arm's pose while keys are held, and solves IK on its own copy of the
arm model; like a leader arm it needs nothing from the robot.  Key events come from the
desktop (pynput) or from :meth:`PiperKeyboard.press` / :meth:`PiperKeyboard.release`.
"""

from __future__ import annotations

import threading

import numpy as np

from lerobot_imagine.envs.experts import GRIPPER_CLOSED, GRIPPER_OPEN
from lerobot_imagine.envs.ik import ArmIK, tool_down_rotation
from lerobot_imagine.envs.piper_env import HOME_ARM, HOME_GRIPPER
from lerobot_imagine.envs.scene import ARM_SIDES, build_workcell_spec

from .config_piper_keyboard import PiperKeyboardConfig
from .joint_teleoperator import PiperJointTeleoperator

#: key -> (axis, sign): axes 0-2 move the tool (x, y, z), axis 3 turns it.
MOTION_KEYS = {
    "w": (0, 1.0), "s": (0, -1.0), "a": (1, 1.0), "d": (1, -1.0),
    "r": (2, 1.0), "f": (2, -1.0), "q": (3, 1.0), "e": (3, -1.0),
}
GRIPPER_KEY = "space"
SWITCH_KEY = "tab"
#: The tool stays inside this box (m, world frame) so IK always has a solution.
WORKSPACE = np.array([[0.10, -0.35, 0.02], [0.48, 0.35, 0.11]])


class PiperKeyboard(PiperJointTeleoperator):
    config_class = PiperKeyboardConfig
    name = "piper_keyboard"

    def __init__(self, config: PiperKeyboardConfig):
        super().__init__(config)
        model = build_workcell_spec().compile()
        self.ik = {side: ArmIK(model, side) for side in ARM_SIDES}
        self.active = "left"
        self._held: set[str] = set()
        self._lock = threading.Lock()
        self._listener = None
        self.reset_pose()

    def reset_pose(self) -> None:
        """Both arms back to the simulator's home pose."""
        self.q = {side: np.array(HOME_ARM, dtype=float) for side in ARM_SIDES}
        self.gripper = {side: HOME_GRIPPER for side in ARM_SIDES}
        self.pos, self.yaw = {}, {}
        for side in ARM_SIDES:
            pos, rot = self.ik[side].tool_pose(self.q[side])
            self.pos[side], self.yaw[side] = pos, float(np.arctan2(rot[1, 0], rot[0, 0]))

    def connect(self, calibrate: bool = True) -> None:
        if self.config.listen:
            try:
                from pynput import keyboard
            except Exception as exc:  # no desktop session, or pynput missing
                raise RuntimeError(
                    f"piper_keyboard reads the desktop keyboard through pynput, which could not start ({exc}). "
                    "Install it with `pip install -e \".[teleop]\"` and run in a desktop session, or use "
                    "--teleop.listen=false to send key events from code."
                ) from exc

            def name(key) -> str:
                return getattr(key, "char", None) or getattr(key, "name", str(key))

            self._listener = keyboard.Listener(
                on_press=lambda key: self.press(name(key)), on_release=lambda key: self.release(name(key))
            )
            self._listener.start()
        self._connected = True

    def press(self, key: str) -> None:
        with self._lock:
            if key == GRIPPER_KEY:
                opening = self.gripper[self.active]
                self.gripper[self.active] = GRIPPER_CLOSED if opening > GRIPPER_OPEN / 2 else GRIPPER_OPEN
            elif key == SWITCH_KEY:
                self.active = "right" if self.active == "left" else "left"
            elif key in MOTION_KEYS:
                self._held.add(key)

    def release(self, key: str) -> None:
        with self._lock:
            self._held.discard(key)

    def get_action(self) -> dict:
        dt = 1.0 / self.config.fps
        with self._lock:
            side, held = self.active, set(self._held)
        velocity = np.zeros(4)
        for key in held:
            axis, sign = MOTION_KEYS[key]
            velocity[axis] += sign
        self.pos[side] = np.clip(self.pos[side] + velocity[:3] * self.config.linear_speed * dt, *WORKSPACE)
        self.yaw[side] += velocity[3] * self.config.yaw_speed * dt
        action = []
        for arm in ARM_SIDES:
            self.q[arm] = self.ik[arm].solve(self.q[arm], self.pos[arm], tool_down_rotation(self.yaw[arm]), iterations=10)
            action.extend([*self.q[arm], self.gripper[arm]])
        return self.as_action(action)

    def disconnect(self) -> None:
        if self._listener is not None:
            self._listener.stop()
            self._listener = None
        self._connected = False
