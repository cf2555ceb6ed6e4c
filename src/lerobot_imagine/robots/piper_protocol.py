"""What the PIPER's CAN frames carry, and how it maps onto the simulator's units.

Everything here is read off ``piper_sdk`` 0.6.2 (protocol V2): the integer units of the
frames (``piper_msgs/msg_v2/feedback/*.py``, ``interface/piper_interface_v2.py``) and the
firmware's joint limits and gripper range (``piper_param/piper_param_manager.py``).  The
``piper`` robot decodes with these conversions and the emulator encodes with them, so a
value makes the round trip sim -> CAN -> robot unchanged up to the frames' resolution.

| quantity | on the bus (SDK) | in datasets (as ``piper_sim``) |
|---|---|---|
| joint 1-6 position | int32, 0.001 deg | rad |
| gripper position | int32, 0.001 mm of stroke (finger to finger, 0-70 mm) | m per finger (0-0.035) |
| joint 1-6 effort | int16 motor current, 0.001 A; the SDK turns it into 0.001 N·m with a fixed coefficient per joint | N·m |
| gripper effort | int16, 0.001 N·m | N (finger force, see ``GRIPPER_NEWTONS_PER_NM``) |

The joint efforts are derived from motor current (``ArmMsgFeedbackHighSpd.cal_effort``:
1.18125 for joints 1-3, 0.95844 for joints 4-6), not measured by a torque sensor.
"""

from __future__ import annotations

import math

import numpy as np
from piper_sdk.piper_msgs.msg_v2 import ArmMsgFeedbackHighSpd
from piper_sdk.piper_param.piper_param_manager import C_PiperParamManager

from lerobot_imagine.envs.ik import ARM_JOINTS
from lerobot_imagine.envs.piper_env import HOME_ARM, HOME_GRIPPER

#: Joints per arm in the frames' order: joints 1-6, then the gripper.
ARM_DOF = 7
#: One arm's home pose (joints 1-6 in rad, the gripper in m per finger), the simulator's start pose.
HOME_POSE = np.array([*HOME_ARM, HOME_GRIPPER])
#: Status frame 0x2A1 (``arm_feedback_status.py``): control mode and arm status.
CTRL_MODE_STANDBY, CTRL_MODE_CAN = 0x00, 0x01
ARM_STATUS_NORMAL, ARM_STATUS_EMERGENCY_STOP = 0x00, 0x01
#: 0x151 (``MotionCtrl_2``): MOVE J, position-velocity (not MIT) mode.
MOVE_J, POSITION_VELOCITY_MODE = 0x01, 0x00
#: 0x150 byte 0 (``MotionCtrl_1``): emergency stop, resume.
EMERGENCY_STOP, RESUME = 0x01, 0x02
#: 0x471 (``EnableArm`` / ``DisableArm``): the flags, and the motor number meaning "all".
MOTOR_ENABLE, MOTOR_DISABLE, ALL_MOTORS = 0x02, 0x01, 7
#: 0x159 byte 6 (``GripperCtrl``): 0x00 disable, 0x01 enable, 0x03 enable and clear errors.
GRIPPER_DISABLE, GRIPPER_ENABLE = 0x00, 0x01
GRIPPER_ENABLE_CODES = (0x01, 0x03)
#: Driver status bit 6 (``ArmMsgFeedbackLowSpd``, also the gripper's status byte): enabled.
DRIVER_ENABLED_BIT = 1 << 6
#: Joint feedback and command frames count in 0.001 degree.
MILLIDEGREES_PER_RAD = 1000 * 180 / math.pi
#: Gripper frames count stroke (distance between the fingers) in 0.001 mm; the sim's
#: gripper value is one finger's travel in m, half the stroke.
MICROMETRES_OF_STROKE_PER_FINGER_M = 2 * 1e6
#: The sim's gripper effort is the finger force in N; the SDK reports the gripper's effort
#: in 0.001 N·m with a command range of 0-5 N·m.  This factor maps that range onto the
#: sim's ±40 N gripper force range.  It is an assumption (no lever arm is published): the
#: gripper's effort column has the right sign and scale, not a calibrated value.
GRIPPER_NEWTONS_PER_NM = 8.0
#: ``node id -> coefficient`` turning motor current (0.001 A) into effort (0.001 N·m),
#: taken from the SDK's own ``cal_effort`` so the two can never disagree.
CURRENT_TO_EFFORT = {joint: ArmMsgFeedbackHighSpd(can_id=0x250 + joint).cal_effort(1) for joint in range(1, 7)}

_FIRMWARE = C_PiperParamManager().GetPiperParamOrigin()
#: The firmware's joint limits (rad) for joints 1-6, and the gripper's range as one
#: finger's travel (m; the SDK gives the stroke, 0-0.07 m).
FIRMWARE_JOINT_LIMITS = np.array([_FIRMWARE["joint_limit"][f"j{i}"] for i in range(1, len(ARM_JOINTS) + 1)])
FIRMWARE_GRIPPER_LIMITS = np.array(_FIRMWARE["gripper_range"]) / 2


def joints_to_millidegrees(joints_rad) -> list[int]:
    return [round(float(q) * MILLIDEGREES_PER_RAD) for q in joints_rad]


def millidegrees_to_rad(values) -> np.ndarray:
    return np.asarray(values, dtype=np.float64) / MILLIDEGREES_PER_RAD


def gripper_to_stroke(finger_m: float) -> int:
    return round(float(finger_m) * MICROMETRES_OF_STROKE_PER_FINGER_M)


def stroke_to_gripper(stroke: int) -> float:
    return stroke / MICROMETRES_OF_STROKE_PER_FINGER_M


def effort_to_current(joint: int, effort_nm: float) -> int:
    """Motor current (0.001 A) whose SDK effort is ``effort_nm`` for joint 1-6."""
    return round(effort_nm * 1000 / CURRENT_TO_EFFORT[joint])


def gripper_force_to_effort(force_n: float) -> int:
    """The gripper effort field (0.001 N·m) for a finger force in N."""
    return round(force_n / GRIPPER_NEWTONS_PER_NM * 1000)


def gripper_effort_to_force(effort: int) -> float:
    return effort / 1000 * GRIPPER_NEWTONS_PER_NM
