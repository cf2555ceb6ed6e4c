"""The real dual-arm AgileX PIPER as a LeRobot ``Robot`` (robot type ``piper``), through
the official ``piper_sdk``.

Features are those of ``piper_sim``, name for name and unit for unit, so datasets,
world models and policies move between sim and real without remapping:
``<joint>.pos`` (14: joints in rad, gripper opening in m per finger), ``<joint>.effort``
(14: joints in N·m, gripper in N) and one ``(H, W, 3)`` image per camera (``left_wrist``,
``right_wrist``, ``top``, resized to ``image_height × image_width``); the action is the
14 absolute ``<joint>.pos`` targets.  The joint efforts are the firmware's current-derived
torque (``piper_sdk`` reports 0.001 N·m, converted to N·m; see
:mod:`~lerobot_imagine.robots.piper_protocol` for every conversion).

Safety (each one tested in ``tests/test_piper_safety.py``):

- targets are clipped to the joint limits (the firmware's, intersected with the sim's
  action ranges, so a policy never asks for what the sim could not do);
- a joint 1-6 target moves at most ``max_relative_target`` rad from the measured
  position per control step;
- an effort above ``effort_stop`` stops both arms (the firmware's emergency stop); the
  episode ends as a severe failure (:attr:`Piper.outcome`), which the RL side scores as
  its absorbing −50, and the arms accept no targets until the next :meth:`Piper.reset`;
- a watchdog: feedback older than ``feedback_timeout_s`` stops both arms and raises
  :class:`PiperFeedbackLost` (a recorder then drops the episode in progress);
- :meth:`Piper.disconnect` (which LeRobot's and this project's recorders call on Ctrl-C
  and on any exception) moves to the folded zero pose and disables the motors.

Episodes follow ``piper_sim``'s interface (``reset``, ``episode_done``, ``outcome``,
``max_episode_steps``, ``task_description``), so ``lerobot-imagine record`` drives both;
a person ends an episode with :meth:`Piper.end_episode` (the ``piper_leader``
teleoperator's success / failure keys).
"""

from __future__ import annotations

import logging
import time

import numpy as np
from lerobot.cameras.utils import make_cameras_from_configs
from lerobot.robots import Robot
from piper_sdk import C_PiperInterface_V2

from lerobot_imagine.envs import JOINT_NAMES, make_task
from lerobot_imagine.envs.scene import ARM_SIDES, CONTROL_HZ, build_workcell_spec

from .config_piper import PiperConfig
from .piper_protocol import (
    ALL_MOTORS,
    ARM_DOF,
    ARM_STATUS_NORMAL,
    CTRL_MODE_CAN,
    EMERGENCY_STOP,
    FIRMWARE_GRIPPER_LIMITS,
    FIRMWARE_JOINT_LIMITS,
    GRIPPER_DISABLE,
    GRIPPER_ENABLE,
    HOME_POSE,
    MOVE_J,
    POSITION_VELOCITY_MODE,
    RESUME,
    gripper_effort_to_force,
    gripper_to_stroke,
    joints_to_millidegrees,
    millidegrees_to_rad,
    stroke_to_gripper,
)
from .piper_sim import DualPiperFeatures

logger = logging.getLogger(__name__)

#: The PIPER's zero pose: the arm folded onto its base, where it can be disabled safely.
REST_POSE = np.zeros(ARM_DOF)
#: A move to home or rest is done when every joint is this close (rad, m).
POSE_TOLERANCE = 0.02


class PiperFeedbackLost(ConnectionError):
    """An arm's feedback went stale (a dropped CAN bus, a powered-off arm): the arms were
    told to stop and the episode in progress is not valid."""


def joint_limits() -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper target limits of the 14 joints: the firmware's limits (joints 1-6)
    and gripper stroke, intersected with the simulator's action ranges."""
    model = build_workcell_spec().compile()
    sim = np.array([model.actuator(name).ctrlrange for name in JOINT_NAMES])
    firmware = np.tile(np.vstack([FIRMWARE_JOINT_LIMITS, FIRMWARE_GRIPPER_LIMITS]), (len(ARM_SIDES), 1))
    return np.maximum(sim[:, 0], firmware[:, 0]), np.minimum(sim[:, 1], firmware[:, 1])


class Piper(DualPiperFeatures, Robot):
    config_class = PiperConfig
    name = "piper"

    def __init__(self, config: PiperConfig):
        super().__init__(config)
        self.config = config
        self.cameras = make_cameras_from_configs(config.cameras)
        self.arms: dict[str, C_PiperInterface_V2] = {}
        self.emulator = None
        self.lower, self.upper = joint_limits()
        self.effort_stop = np.tile(np.asarray(config.effort_stop, dtype=np.float64), len(ARM_SIDES))
        self.episode_index = -1
        self.episode_seed = config.seed
        self.episode_done = False
        self.stopped = False
        self.outcome = {"is_success": False, "is_severe_failure": False, "failure": ""}
        self._task = make_task(config.task)
        self._steps = 0

    # -- LeRobot's Robot interface -------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return bool(self.arms)

    @property
    def is_calibrated(self) -> bool:
        """The PIPER keeps its joint zero in firmware (see the zero pose in docs/real-piper.md)."""
        return True

    def calibrate(self) -> None:
        """Nothing to do here: the zero pose is set once with the SDK's tools, on the arm."""

    def configure(self) -> None:
        """Put both arms in CAN joint-position control at ``speed_percent``, and wait until
        their status frames say so."""
        for side, arm in self.arms.items():
            wait_until(lambda arm=arm: arm.GetArmStatus().arm_status.ctrl_mode.value == CTRL_MODE_CAN,
                       self.config.connect_timeout_s,
                       lambda side=side, arm=arm: f"The {side} PIPER on CAN {self.config.channels[side]!r} did not "
                       f"enter CAN control mode within {self.config.connect_timeout_s} s (status: "
                       f"{arm.GetArmStatus().arm_status.ctrl_mode}); is a teach pendant or another program in control?",
                       lambda arm=arm: arm.MotionCtrl_2(CTRL_MODE_CAN, MOVE_J, self.config.speed_percent,
                                                        POSITION_VELOCITY_MODE))

    def connect(self, calibrate: bool = True) -> None:
        if self.is_connected:
            raise RuntimeError(f"{self} is already connected.")
        if self.config.emulated:
            from .piper_emulator import EmulatedPiper

            self.emulator = EmulatedPiper(self.config.id, self.config.task, self.config.channels, self.config.seed,
                                          self.config.emulated_feedback_hz)
        try:
            for side, channel in self.config.channels.items():
                self.arms[side] = open_arm(channel, self.config.can_interface)
            self._wait_for_feedback()
            self._enable()
            self.configure()
            for cam in self.cameras.values():
                cam.connect()
        except BaseException:
            self._close()
            raise

    def get_observation(self) -> dict:
        self._require_connected()
        positions, efforts = self._read()
        obs = {f"{joint}.pos": float(v) for joint, v in zip(JOINT_NAMES, positions, strict=True)}
        obs.update({f"{joint}.effort": float(v) for joint, v in zip(JOINT_NAMES, efforts, strict=True)})
        for name, cam in self.cameras.items():
            obs[name] = self._resize(cam.async_read())
        return obs

    def send_action(self, action: dict) -> dict:
        """Send the 14 joint targets, made safe; returns the targets actually sent (the held
        positions once the arms are stopped)."""
        self._require_connected()
        missing = [f"{joint}.pos" for joint in JOINT_NAMES if f"{joint}.pos" not in action]
        if missing:
            raise ValueError(f"piper action is missing {missing}; expected one target per joint.")
        goal = np.array([action[f"{joint}.pos"] for joint in JOINT_NAMES], dtype=np.float64)
        if not np.all(np.isfinite(goal)):
            bad = [JOINT_NAMES[i] for i in np.flatnonzero(~np.isfinite(goal))]
            raise ValueError(f"piper action has NaN or inf targets for {bad}; nothing was sent.")
        present, _ = self._read()
        if self.stopped:
            return self._as_action(present)
        target = self.safe_target(goal, present)
        self._command(target)
        self._steps += 1
        if self._steps >= self.max_episode_steps:
            self.end_episode("timeout")
        return self._as_action(target)

    def disconnect(self) -> None:
        """Move to the folded zero pose (when the feedback is alive and the arms are not
        stopped), disable every motor, close the buses, cameras and emulator."""
        if not self.is_connected:
            return
        try:
            if self.config.rest_on_disconnect and not self.stopped:
                self.move_to(REST_POSE, "the rest (zero) pose")
        except (PiperFeedbackLost, TimeoutError, RuntimeError) as exc:
            logger.warning(f"Disabling the PIPER arms where they are, not at the rest pose: {exc}")
        finally:
            for arm in self.arms.values():
                arm.DisableArm(ALL_MOTORS)
                arm.GripperCtrl(0, 0, GRIPPER_DISABLE, 0)
            self._close()

    # -- episodes (the interface piper_sim offers the recorder) -----------------------------
    @property
    def task_description(self) -> str:
        return self._task.description

    @property
    def max_episode_steps(self) -> int:
        return self._task.max_episode_steps

    def reset(self, seed: int | None = None) -> None:
        """Start an episode: recover from a safety stop, then move both arms to the home pose.
        In emulation the simulated scene is set up again with ``seed`` (a person does it on
        the real table)."""
        self._require_connected()
        self.episode_index += 1
        self.episode_seed = self.config.seed + self.episode_index if seed is None else seed
        self._steps = 0
        if self.stopped:
            logger.warning("Releasing the PIPER arms from their stop (0x150 resume). On a real arm this drops the "
                           "motor power for a moment (piper_sdk: ResetPiper): support the arms.")
            for side, arm in self.arms.items():
                wait_until(lambda arm=arm: arm.GetArmStatus().arm_status.arm_status.value == ARM_STATUS_NORMAL,
                           self.config.connect_timeout_s,
                           lambda side=side, arm=arm: f"The {side} PIPER on CAN {self.config.channels[side]!r} "
                           f"stayed in {arm.GetArmStatus().arm_status.arm_status} after a resume.",
                           lambda arm=arm: arm.EmergencyStop(RESUME))
            self._enable()
            self.configure()
            self.stopped = False
        if self.emulator is not None:
            reset_at = time.time()
            self.emulator.workcell.reset(self.episode_seed)
            self._wait_for_feedback(since=reset_at)  # readings of the new scene, not of the old one
        self.move_to(HOME_POSE, "the home pose")
        self.episode_done = False
        self.outcome = {"is_success": False, "is_severe_failure": False, "failure": ""}

    def end_episode(self, outcome: str) -> None:
        """End the episode: ``success``, ``failure`` (a person's verdict), ``severe`` (a person
        saw damage: the RL side's absorbing failure) or ``timeout``."""
        if outcome not in ("success", "failure", "severe", "timeout"):
            raise ValueError(f"Episode outcome must be success, failure, severe or timeout; got {outcome!r}.")
        if not self.episode_done:
            self.episode_done = True
            self.outcome = {"is_success": outcome == "success", "is_severe_failure": outcome == "severe",
                            "failure": {"failure": "marked failed", "severe": "marked severe failure"}.get(outcome, "")}

    # -- safety ---------------------------------------------------------------------------
    def safe_target(self, goal: np.ndarray, present: np.ndarray) -> np.ndarray:
        """``goal`` clipped to the joint limits, then limited to ``max_relative_target`` per
        step from ``present`` on joints 1-6."""
        target = np.clip(goal, self.lower, self.upper)
        if self.config.max_relative_target is not None:
            step = self.config.max_relative_target
            arm_joints = [i for i, joint in enumerate(JOINT_NAMES) if not joint.endswith("gripper")]
            target[arm_joints] = present[arm_joints] + np.clip(target[arm_joints] - present[arm_joints], -step, step)
        return target

    def move_to(self, pose: np.ndarray, what: str) -> None:
        """Drive both arms to ``pose`` (7 values per arm) at the safe step rate; a pose not
        reached within ``move_time_s`` is an error."""
        goal = np.tile(pose, len(ARM_SIDES))
        deadline = time.monotonic() + self.config.move_time_s
        while True:
            present, _ = self._read()
            if self.stopped:
                raise RuntimeError(f"The PIPER arms were stopped on the way to {what}: {self.outcome['failure']}.")
            if np.max(np.abs(present - goal)) < POSE_TOLERANCE:
                return
            if time.monotonic() > deadline:
                far = JOINT_NAMES[int(np.argmax(np.abs(present - goal)))]
                raise TimeoutError(f"The PIPER arms did not reach {what} within {self.config.move_time_s} s "
                                   f"(--robot.move_time_s); {far} is furthest off.")
            self._command(self.safe_target(goal, present))
            time.sleep(1.0 / CONTROL_HZ)

    def _stop(self, reason: str) -> None:
        """Emergency-stop both arms and end the episode as a severe failure."""
        for arm in self.arms.values():
            arm.EmergencyStop(EMERGENCY_STOP)
        self.stopped = True
        logger.warning(f"PIPER stopped: {reason}.")
        self.episode_done = True
        self.outcome = {"is_success": False, "is_severe_failure": True, "failure": reason}

    # -- the bus ----------------------------------------------------------------------------
    def _read(self) -> tuple[np.ndarray, np.ndarray]:
        """(positions, efforts) of the 14 joints in the sim's units.  The watchdog and the
        effort stop run here, on every reading."""
        now = time.time()
        positions, efforts = [], []
        for side, arm in self.arms.items():
            joints, gripper, drivers = arm.GetArmJointMsgs(), arm.GetArmGripperMsgs(), arm.GetArmHighSpdInfoMsgs()
            age = now - min(joints.time_stamp, gripper.time_stamp, drivers.time_stamp)
            if age > self.config.feedback_timeout_s:
                self._stop(f"{side} arm feedback lost")
                raise PiperFeedbackLost(
                    f"No feedback from the {side} PIPER on CAN {self.config.channels[side]!r} for {age:.2f} s "
                    f"(limit {self.config.feedback_timeout_s} s, --robot.feedback_timeout_s); both arms were told "
                    f"to stop. Check the arm's power and CAN cable (`ip -details link show "
                    f"{self.config.channels[side]}`)."
                )
            state = joints.joint_state
            positions.extend(millidegrees_to_rad([state.joint_1, state.joint_2, state.joint_3, state.joint_4,
                                                   state.joint_5, state.joint_6]))
            positions.append(stroke_to_gripper(gripper.gripper_state.grippers_angle))
            efforts.extend(getattr(drivers, f"motor_{i}").effort / 1000 for i in range(1, 7))
            efforts.append(gripper_effort_to_force(gripper.gripper_state.grippers_effort))
        efforts = np.array(efforts)
        over = np.flatnonzero(np.abs(efforts) > self.effort_stop)
        if over.size and not self.stopped:
            i = over[0]
            unit = "N" if JOINT_NAMES[i].endswith("gripper") else "N·m"
            self._stop(f"{JOINT_NAMES[i]} effort {efforts[i]:+.2f} {unit} above the {self.effort_stop[i]:g} {unit} "
                       f"stop threshold (--robot.effort_stop)")
        return np.array(positions), efforts

    def _command(self, target: np.ndarray) -> None:
        if self.stopped:
            return
        for i, (side, arm) in enumerate(self.arms.items()):
            part = target[i * ARM_DOF:(i + 1) * ARM_DOF]
            arm.MotionCtrl_2(CTRL_MODE_CAN, MOVE_J, self.config.speed_percent, POSITION_VELOCITY_MODE)
            arm.JointCtrl(*joints_to_millidegrees(part[:6]))
            arm.GripperCtrl(gripper_to_stroke(part[6]), round(self.config.gripper_effort * 1000), GRIPPER_ENABLE, 0)

    def _wait_for_feedback(self, since: float = 0.0) -> None:
        """Wait for joint and driver feedback from both arms newer than ``since``."""
        for side, arm in self.arms.items():
            wait_until(lambda arm=arm: min(arm.GetArmJointMsgs().time_stamp, arm.GetArmGripperMsgs().time_stamp,
                                           arm.GetArmHighSpdInfoMsgs().time_stamp) > since,
                       self.config.connect_timeout_s,
                       lambda side=side: f"No feedback from the {side} PIPER on CAN {self.config.channels[side]!r} "
                       f"within {self.config.connect_timeout_s} s. Is the arm powered, its USB-CAN adapter on that "
                       f"interface and the interface up at 1 Mbit/s (see CAN setup in docs/real-piper.md)?")

    def _enable(self) -> None:
        effort = round(self.config.gripper_effort * 1000)
        for side, arm in self.arms.items():
            def enable(arm=arm):
                arm.EnableArm(ALL_MOTORS)
                arm.GripperCtrl(0, effort, GRIPPER_ENABLE, 0)

            wait_until(lambda arm=arm: all(arm.GetArmEnableStatus())
                       and arm.GetArmGripperMsgs().gripper_state.foc_status.driver_enable_status,
                       self.config.connect_timeout_s,
                       lambda side=side, arm=arm: f"The {side} PIPER on CAN {self.config.channels[side]!r} did not "
                       f"enable its motors within {self.config.connect_timeout_s} s (enabled: "
                       f"{arm.GetArmEnableStatus()}). Check the emergency-stop button and the arm's error state "
                       f"(piper_sdk GetArmStatus()).", enable)

    def _resize(self, image: np.ndarray) -> np.ndarray:
        size = (self.config.image_height, self.config.image_width)
        if image.shape[:2] == size:
            return image
        import cv2

        return cv2.resize(image, size[::-1], interpolation=cv2.INTER_AREA)

    def _as_action(self, target: np.ndarray) -> dict:
        return {f"{joint}.pos": float(v) for joint, v in zip(JOINT_NAMES, target, strict=True)}

    def _close(self) -> None:
        for side, arm in self.arms.items():
            close_arm(self.config.channels[side], arm)
        self.arms = {}
        for cam in self.cameras.values():
            if cam.is_connected:
                cam.disconnect()
        if self.emulator is not None:
            self.emulator.stop()

    def _require_connected(self) -> None:
        if not self.is_connected:
            raise RuntimeError(f"{self} is not connected; call connect() first.")


def wait_until(done, timeout_s: float, message, poke=None) -> None:
    """Poll ``done()`` (calling ``poke()`` before each try) until it holds; after
    ``timeout_s`` raise ``ConnectionError(message())``."""
    deadline = time.monotonic() + timeout_s
    while not done():
        if time.monotonic() > deadline:
            raise ConnectionError(message())
        if poke is not None:
            poke()
        time.sleep(0.01)


def open_arm(channel: str, interface: str) -> C_PiperInterface_V2:
    """The SDK's interface to the arm on CAN ``channel``, its reader thread started."""
    arm = C_PiperInterface_V2(channel, judge_flag=False, can_auto_init=False)
    try:
        arm.CreateCanBus(channel, bustype=interface, judge_flag=interface == "socketcan")
    except ConnectionError as exc:
        raise ConnectionError(f"Could not open CAN interface {channel!r} ({interface}): {exc}. Is it up "
                              f"(`ip link show {channel}`)? See CAN setup in docs/real-piper.md.") from exc
    if arm.GetCanBus().recv_bus is None:
        C_PiperInterface_V2._instances.pop(channel, None)
        raise ConnectionError(f"python-can could not open CAN interface {channel!r} ({interface}). Is it up "
                              f"(`ip link show {channel}`)? See CAN setup in docs/real-piper.md.")
    arm.ConnectPort()
    return arm


def close_arm(channel: str, arm: C_PiperInterface_V2) -> None:
    """Stop the SDK's reader and close the bus.  The SDK keeps one interface per CAN name
    for the whole process and cannot restart its reader thread, so the cached one is
    dropped: the next :func:`open_arm` on ``channel`` starts afresh."""
    arm.DisconnectPort()
    C_PiperInterface_V2._instances.pop(channel, None)
