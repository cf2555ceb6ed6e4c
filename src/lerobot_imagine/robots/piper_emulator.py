"""An emulator of the PIPER's CAN firmware on python-can's ``virtual`` bus, with the
MuJoCo simulator as the physics behind it.

With ``--robot.can_interface=virtual`` (and ``--teleop.can_interface=virtual``) the real
``piper`` robot and ``piper_leader`` teleoperator code talk through the real ``piper_sdk``
to these emulated arms instead of hardware: every command and every reading crosses an
(in-process) CAN bus as the firmware's frames.  It is for trying the real-robot commands
without an arm, and for the tests.

What the emulated firmware does (frame layouts read off ``piper_sdk`` 0.6.2, protocol V2:
``protocol/protocol_v2/piper_protocol_v2.py``, ``piper_msgs/msg_v2/can_id.py`` and
``piper_msgs/msg_v2/feedback/*.py``):

- a follower arm sends, ``feedback_hz`` times a second, its status (0x2A1), joint angles
  (0x2A5-0x2A7), gripper (0x2A8) and the motor drivers' high-speed frames (0x251-0x256:
  the current the SDK turns into effort); the low-speed driver frames (0x261-0x266, with
  the enable bit) at a tenth of that rate;
- it obeys motor enable/disable (0x471), the control mode (0x151: only ``CAN command
  control`` + ``MOVE J`` moves the arm), joint targets (0x155-0x157), gripper commands
  (0x159) and the emergency stop / resume (0x150); stopped or disabled, it holds its pose;
- a leader arm (a teaching-input arm in linkage mode) sends its joint and gripper
  positions as joint-control frames (0x155-0x157, 0x159), the way the real one drives
  its follower; its pose is :attr:`PiperLeaderEmulator.pose`, or the task's scripted
  expert when ``expert`` motion is chosen (an emulated human).

The physics run in real time: one ``PiperEnv`` step (30 Hz, both arms) per control
period, in a thread.  Cameras are rendered from the same simulation on request
(:class:`~lerobot_imagine.robots.piper_emulated_camera.PiperEmulatedCamera`).

Differences from a real arm: a disabled emulated arm holds its pose instead of sagging,
the firmware's own collision protection, trajectory planning speed and error codes are
not modelled, and the firmware version query (0x4AF) is not answered.
"""

from __future__ import annotations

import struct
import threading
import time

import can
import mujoco
import numpy as np
from piper_sdk.piper_msgs.msg_v2 import ArmMsgType, CanIDPiper, PiperMessage
from piper_sdk.protocol.protocol_v2 import C_PiperParserV2

from lerobot_imagine.envs import JOINT_NAMES, PiperEnv
from lerobot_imagine.envs.scene import ARM_SIDES, CONTROL_HZ

from .piper_protocol import (
    ALL_MOTORS,
    ARM_DOF,
    ARM_STATUS_EMERGENCY_STOP,
    ARM_STATUS_NORMAL,
    CTRL_MODE_CAN,
    CTRL_MODE_STANDBY,
    DRIVER_ENABLED_BIT,
    EMERGENCY_STOP,
    GRIPPER_ENABLE,
    GRIPPER_ENABLE_CODES,
    HOME_POSE,
    MOTOR_DISABLE,
    MOTOR_ENABLE,
    MOVE_J,
    RESUME,
    effort_to_current,
    gripper_force_to_effort,
    gripper_to_stroke,
    joints_to_millidegrees,
    millidegrees_to_rad,
    stroke_to_gripper,
)

#: Running emulated workcells by the id of the ``piper`` robot that started them, so the
#: emulated cameras and leader arms find the simulation they belong to.
WORKCELLS: dict[str, EmulatedWorkcell] = {}

#: Bus voltage (0.1 V) and temperatures (°C) the emulated drivers report.
DRIVER_VOLTAGE, DRIVER_TEMPERATURE = 240, 30
LOW_SPEED_DIVIDER = 10


def _frame(can_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


class EmulatedArm:
    """The firmware state of one follower arm: what it was told, and what it holds."""

    def __init__(self, home: np.ndarray):
        self.target = home.copy()
        self.enabled = np.zeros(ARM_DOF, dtype=bool)  # joints 1-6, then the gripper
        self.ctrl_mode = CTRL_MODE_STANDBY
        self.move_mode = MOVE_J
        self.emergency_stop = False
        #: Every 0x150 emergency stop it received, and every 0x471 disable, for inspection.
        self.emergency_stops = 0
        self.disables = 0

    @property
    def follows_targets(self) -> bool:
        return self.ctrl_mode == CTRL_MODE_CAN and self.move_mode == MOVE_J and not self.emergency_stop

    def enable(self, motor: int, flag: int) -> None:
        selected = slice(0, 6) if motor == ALL_MOTORS else slice(motor - 1, motor)
        self.enabled[selected] = flag == MOTOR_ENABLE
        if flag == MOTOR_DISABLE:
            self.disables += 1


class EmulatedWorkcell:
    """The simulated dual-arm PIPER behind the emulated CAN buses: physics in real time,
    one :class:`EmulatedArm` per side, the latest joint positions and efforts."""

    def __init__(self, task: str, seed: int = 0):
        self.env = PiperEnv(task, cameras=())
        self.lock = threading.RLock()
        self.seed = seed
        self.home = HOME_POSE.copy()
        self.arms = {side: EmulatedArm(self.home) for side in ARM_SIDES}
        self.expert = None
        self.expert_action = np.tile(self.home, 2)
        self._renderers: dict[tuple[str, int, int], mujoco.Renderer] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.reset(seed)

    # -- what the buses read and write ---------------------------------------------------
    def state(self, side: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(positions, velocities, efforts) of one arm's 7 joints, in the sim's units."""
        offset = ARM_SIDES.index(side) * ARM_DOF
        part = slice(offset, offset + ARM_DOF)
        with self.lock:
            return self.position[part].copy(), self.velocity[part].copy(), self.effort[part].copy()

    def use_expert(self) -> None:
        """Drive :attr:`expert_action` with the task's (noise-free) scripted expert,
        restarted at every reset."""
        with self.lock:
            self.expert = self.env.make_expert(seed=self.seed)

    def reset(self, seed: int) -> None:
        """A new episode of the task (the scene is set up again, as a person would)."""
        with self.lock:
            self.seed = seed
            observation, _ = self.env.reset(seed=seed)
            self._observe(observation)
            self.velocity = np.zeros(len(JOINT_NAMES))
            self._held = {side: self.position[i * ARM_DOF:(i + 1) * ARM_DOF].copy() for i, side in enumerate(ARM_SIDES)}
            for arm in self.arms.values():
                arm.target = self.home.copy()
            if self.expert is not None:
                self.expert = self.env.make_expert(seed=seed)

    def render(self, camera: str, height: int, width: int) -> np.ndarray:
        """One RGB frame of ``camera`` now (a renderer per camera and size, made on first use)."""
        key = (camera, height, width)
        renderer = self._renderers.get(key)
        if renderer is None:
            renderer = self._renderers[key] = mujoco.Renderer(self.env.model, height, width)
        with self.lock:
            renderer.update_scene(self.env.data, camera=camera)
        return renderer.render()

    # -- physics ---------------------------------------------------------------------------
    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="piper-emulated-physics", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()

    def step(self) -> None:
        """One control step.  A joint whose motor is enabled, of an arm in CAN joint control
        and not stopped, moves toward its target; every other joint holds the position it
        had when it stopped following."""
        with self.lock:
            following = [self.arms[side].enabled & self.arms[side].follows_targets for side in ARM_SIDES]
            command = [np.where(mask, self.arms[side].target, self._held[side])
                       for side, mask in zip(ARM_SIDES, following, strict=True)]
            previous = self.position.copy()
            observation, *_ = self.env.step(np.concatenate(command))
            self._observe(observation)
            self.velocity = (self.position - previous) * CONTROL_HZ
            for i, (side, mask) in enumerate(zip(ARM_SIDES, following, strict=True)):
                self._held[side] = np.where(mask, self.position[i * ARM_DOF:(i + 1) * ARM_DOF], self._held[side])
            if self.expert is not None:
                self.expert_action = np.asarray(self.expert(), dtype=np.float64)

    def _observe(self, observation: dict) -> None:
        self.position = observation["agent_pos"].astype(np.float64)
        self.effort = observation["torque"].astype(np.float64)

    def _run(self) -> None:
        period = 1.0 / CONTROL_HZ
        next_tick = time.perf_counter()
        while not self._stop.is_set():
            self.step()
            next_tick = max(next_tick + period, time.perf_counter() - period)  # late steps are not made up in bursts
            self._stop.wait(max(0.0, next_tick - time.perf_counter()))


class _BusEmulator:
    """One emulated device on one virtual CAN channel: a thread that answers commands as
    they arrive and sends its periodic frames ``feedback_hz`` times a second.

    :meth:`mute` stops the periodic frames while commands are still obeyed (feedback gone
    stale); :meth:`drop` makes the device neither send nor obey anything (a pulled cable).
    """

    def __init__(self, channel: str, feedback_hz: float):
        if feedback_hz <= 0:
            raise ValueError(f"The emulated PIPER on {channel!r} needs a feedback rate > 0 Hz, got {feedback_hz}.")
        self.channel = channel
        self.feedback_hz = feedback_hz
        self.muted = False
        self.dropped = False
        self._parser = C_PiperParserV2()
        self._bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"piper-emulator-{channel}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()
        self._bus.shutdown()

    def mute(self) -> None:
        self.muted = True

    def drop(self) -> None:
        self.dropped = True

    def handle(self, message: can.Message) -> None:
        """Obey one received frame (a leader arm obeys nothing)."""

    def frames(self, tick: int) -> list[can.Message]:
        """The periodic frames of the ``tick``-th period."""
        raise NotImplementedError

    def _encode(self, msg: PiperMessage) -> can.Message:
        frame = can.Message(is_extended_id=False)
        self._parser.EncodeMessage(msg, frame)
        return _frame(frame.arbitration_id, bytes(frame.data))

    def _run(self) -> None:
        period = 1.0 / self.feedback_hz
        next_tick, tick = time.perf_counter(), 0
        while not self._stop.is_set():
            message = self._bus.recv(max(0.0, next_tick - time.perf_counter()))
            if message is not None and not self.dropped:
                self.handle(message)
            now = time.perf_counter()
            if now < next_tick:
                continue
            if not (self.muted or self.dropped):
                for frame in self.frames(tick):
                    self._bus.send(frame)
            tick += 1
            next_tick = max(next_tick + period, now)
        while (message := self._bus.recv(0)) is not None:  # what was sent before the stop still arrives
            if not self.dropped:
                self.handle(message)


class PiperArmEmulator(_BusEmulator):
    """The firmware of one follower arm (``side`` of ``workcell``) on CAN ``channel``."""

    def __init__(self, channel: str, workcell: EmulatedWorkcell, side: str, feedback_hz: float = 100.0):
        super().__init__(channel, feedback_hz)
        self.workcell = workcell
        self.side = side
        self.arm = workcell.arms[side]

    def handle(self, message: can.Message) -> None:
        can_id, data = message.arbitration_id, bytes(message.data)
        arm = self.arm
        with self.workcell.lock:
            if can_id == CanIDPiper.ARM_MOTOR_ENABLE_DISABLE_CONFIG.value:
                arm.enable(motor=data[0], flag=data[1])
                return
            if can_id == CanIDPiper.ARM_MOTION_CTRL_1.value:
                if data[0] == EMERGENCY_STOP:
                    arm.emergency_stop = True
                    arm.emergency_stops += 1
                elif data[0] == RESUME:
                    arm.emergency_stop = False
                    arm.ctrl_mode = CTRL_MODE_STANDBY
                return
            msg = PiperMessage()
            if not self._parser.DecodeMessage(message, msg):
                return
            if msg.type_ == ArmMsgType.PiperMsgMotionCtrl_2:
                arm.ctrl_mode, arm.move_mode = msg.arm_motion_ctrl_2.ctrl_mode, msg.arm_motion_ctrl_2.move_mode
            elif msg.type_ == ArmMsgType.PiperMsgJointCtrl_12:
                arm.target[0:2] = millidegrees_to_rad([msg.arm_joint_ctrl.joint_1, msg.arm_joint_ctrl.joint_2])
            elif msg.type_ == ArmMsgType.PiperMsgJointCtrl_34:
                arm.target[2:4] = millidegrees_to_rad([msg.arm_joint_ctrl.joint_3, msg.arm_joint_ctrl.joint_4])
            elif msg.type_ == ArmMsgType.PiperMsgJointCtrl_56:
                arm.target[4:6] = millidegrees_to_rad([msg.arm_joint_ctrl.joint_5, msg.arm_joint_ctrl.joint_6])
            elif msg.type_ == ArmMsgType.PiperMsgGripperCtrl:
                arm.target[6] = stroke_to_gripper(msg.arm_gripper_ctrl.grippers_angle)
                arm.enabled[6] = msg.arm_gripper_ctrl.status_code in GRIPPER_ENABLE_CODES

    def frames(self, tick: int) -> list[can.Message]:
        position, velocity, effort = self.workcell.state(self.side)
        arm = self.arm
        joints = joints_to_millidegrees(position[:6])
        status = ARM_STATUS_EMERGENCY_STOP if arm.emergency_stop else ARM_STATUS_NORMAL
        frames = [
            _frame(CanIDPiper.ARM_STATUS_FEEDBACK.value,
                   struct.pack(">BBBBBBH", arm.ctrl_mode, status, arm.move_mode, 0, 0, 0, 0)),
            _frame(CanIDPiper.ARM_JOINT_FEEDBACK_12.value, struct.pack(">ii", *joints[0:2])),
            _frame(CanIDPiper.ARM_JOINT_FEEDBACK_34.value, struct.pack(">ii", *joints[2:4])),
            _frame(CanIDPiper.ARM_JOINT_FEEDBACK_56.value, struct.pack(">ii", *joints[4:6])),
            _frame(CanIDPiper.ARM_GRIPPER_FEEDBACK.value,
                   struct.pack(">ihBB", gripper_to_stroke(position[6]), gripper_force_to_effort(effort[6]),
                               DRIVER_ENABLED_BIT if arm.enabled[6] else 0, 0)),
        ]
        for joint in range(1, 7):
            speed = int(np.clip(round(velocity[joint - 1] * 1000), -32768, 32767))
            frames.append(_frame(0x250 + joint, struct.pack(">hhi", speed, effort_to_current(joint, effort[joint - 1]),
                                                            round(position[joint - 1] * 1000))))
        if tick % LOW_SPEED_DIVIDER == 0:
            for joint in range(1, 7):
                driver = DRIVER_ENABLED_BIT if arm.enabled[joint - 1] else 0
                frames.append(_frame(0x260 + joint, struct.pack(">HhbBH", DRIVER_VOLTAGE, DRIVER_TEMPERATURE,
                                                                DRIVER_TEMPERATURE, driver, 0)))
        return frames


class PiperLeaderEmulator(_BusEmulator):
    """A leader (teaching-input) arm on CAN ``channel``: it sends its pose as joint-control
    frames.  The pose is :attr:`pose` (7 values in the sim's units, home by default), or,
    with ``expert_of`` naming an emulated ``piper`` robot, the ``side`` of that workcell's
    scripted expert (home until that robot is connected)."""

    def __init__(self, channel: str, side: str, expert_of: str | None = None, feedback_hz: float = 100.0):
        super().__init__(channel, feedback_hz)
        self.side = side
        self.expert_of = expert_of
        self.pose = HOME_POSE.copy()

    def frames(self, tick: int) -> list[can.Message]:
        pose = self.pose
        workcell = WORKCELLS.get(self.expert_of) if self.expert_of is not None else None
        if workcell is not None:
            offset = ARM_SIDES.index(self.side) * ARM_DOF
            with workcell.lock:
                if workcell.expert is None:
                    workcell.use_expert()
                pose = workcell.expert_action[offset:offset + ARM_DOF].copy()
        msg = PiperMessage()
        msg.arm_joint_ctrl.joint_1, msg.arm_joint_ctrl.joint_2, msg.arm_joint_ctrl.joint_3, \
            msg.arm_joint_ctrl.joint_4, msg.arm_joint_ctrl.joint_5, msg.arm_joint_ctrl.joint_6 = \
            joints_to_millidegrees(pose[:6])
        frames = []
        for msg_type in (ArmMsgType.PiperMsgJointCtrl_12, ArmMsgType.PiperMsgJointCtrl_34,
                         ArmMsgType.PiperMsgJointCtrl_56):
            msg.type_ = msg_type
            frames.append(self._encode(msg))
        msg.type_ = ArmMsgType.PiperMsgGripperCtrl
        msg.arm_gripper_ctrl.grippers_angle = gripper_to_stroke(pose[6])
        msg.arm_gripper_ctrl.status_code = GRIPPER_ENABLE
        frames.append(self._encode(msg))
        return frames


class EmulatedPiper:
    """Two emulated follower arms on one simulated workcell, started for the ``piper``
    robot whose id is ``robot_id`` (registered in :data:`WORKCELLS` while running)."""

    def __init__(self, robot_id: str, task: str, channels: dict[str, str], seed: int = 0, feedback_hz: float = 100.0):
        if robot_id in WORKCELLS:
            raise RuntimeError(f"An emulated PIPER workcell for robot id {robot_id!r} is already running; "
                               f"give the second robot another --robot.id.")
        self.robot_id = robot_id
        self.workcell = EmulatedWorkcell(task, seed)
        self.arms = {side: PiperArmEmulator(channels[side], self.workcell, side, feedback_hz) for side in ARM_SIDES}
        self.workcell.start()
        for arm in self.arms.values():
            arm.start()
        WORKCELLS[robot_id] = self.workcell

    def stop(self) -> None:
        WORKCELLS.pop(self.robot_id, None)
        for arm in self.arms.values():
            arm.stop()
        self.workcell.stop()
