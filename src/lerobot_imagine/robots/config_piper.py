"""Configuration of the real dual-arm PIPER robot (LeRobot robot type ``piper``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.cameras import CameraConfig
from lerobot.robots import RobotConfig

from lerobot_imagine.envs import CAMERAS, make_task

from .config_piper_sim import check_image_size, check_seed
from .piper_emulated_camera import PiperEmulatedCameraConfig

#: python-can's in-process bus: selects the emulated arms instead of hardware.
VIRTUAL_INTERFACE = "virtual"
#: Per arm, joints 1-6 (N·m) then the gripper (N): an effort above this stops both arms.
#: Below the simulator's force limits (12, 12, 12, 8, 4, 4 N·m, 40 N), above the holding
#: torques of normal motion (about 4 N·m on joints 2 and 3).
DEFAULT_EFFORT_STOP = [10.0, 10.0, 10.0, 7.0, 3.5, 3.5, 35.0]


@RobotConfig.register_subclass("piper")
@dataclass
class PiperConfig(RobotConfig):
    """Two AgileX PIPER arms on two CAN interfaces, and three cameras, as one LeRobot robot
    with exactly the features of ``piper_sim`` (names, order, units).

    Fields:
        task: which task is set up on the table (``SocketPlugIn``, ``PressButton``,
            ``USBPlugIn``, ``PegInHole``): its instruction is the dataset's task, its time-out
            the episode length, and in emulation it is the simulated scene.
        left_can / right_can: CAN interface of the left / right follower arm.
        can_interface: python-can interface the SDK opens (``socketcan`` for the USB-CAN
            adapters on Linux); ``virtual`` starts the emulated arms (MuJoCo physics) in
            this process instead of talking to hardware.
        cameras: LeRobot camera configs named ``left_wrist``, ``right_wrist``, ``top``
            (``opencv`` or ``intelrealsense``).  Default: none on hardware (an error),
            the emulator's simulated cameras with ``can_interface=virtual``.
        image_height / image_width: every camera image is resized to this (as in piper_sim).
        seed: number of the first episode (the ``episode.seed`` column); in emulation also
            the simulated scene's seed.
        max_relative_target: largest change of a joint 1-6 target per control step (rad),
            relative to the measured position; ``null`` turns the limit off.
        effort_stop: 7 values per arm (joints 1-6 in N·m, gripper in N); a reported effort
            whose magnitude exceeds one stops both arms and ends the episode as a severe failure.
        feedback_timeout_s: the watchdog: joint, gripper or driver feedback older than this
            stops both arms and raises :class:`~lerobot_imagine.robots.piper.PiperFeedbackLost`.
        connect_timeout_s: how long connecting waits for feedback and for the motors to enable.
        speed_percent: the firmware's motion speed (0x151 ``move_spd_rate_ctrl``, 1-100).
        gripper_effort: gripper force setting sent with every gripper command (N·m, 0-5).
        move_time_s: longest time the move to the home pose (each episode start) or to the
            rest pose (disconnect) may take.
        rest_on_disconnect: on disconnect (also after Ctrl-C or an error) move to the zero
            pose (arm folded) before the motors are disabled, so the arm does not drop.
        emulated_feedback_hz: the emulated arms' feedback rate (``can_interface=virtual`` only).
    """

    task: str = "PressButton"
    left_can: str = "can_left"
    right_can: str = "can_right"
    can_interface: str = "socketcan"
    cameras: dict[str, CameraConfig] = field(default_factory=dict)
    image_height: int = 128
    image_width: int = 128
    seed: int = 0
    max_relative_target: float | None = 0.1
    effort_stop: list[float] = field(default_factory=lambda: list(DEFAULT_EFFORT_STOP))
    feedback_timeout_s: float = 0.1
    connect_timeout_s: float = 3.0
    speed_percent: int = 50
    gripper_effort: float = 1.0
    move_time_s: float = 5.0
    rest_on_disconnect: bool = True
    emulated_feedback_hz: float = 100.0

    def __post_init__(self):
        super().__post_init__()
        if self.id is None:
            self.id = "piper"
        make_task(self.task)
        if self.left_can == self.right_can:
            raise ValueError(f"--robot.left_can and --robot.right_can must be two interfaces, both are {self.left_can!r}.")
        if not self.cameras and self.emulated:
            self.cameras = {name: PiperEmulatedCameraConfig(camera=name, workcell=self.id) for name in CAMERAS}
        if sorted(self.cameras) != sorted(CAMERAS):
            raise ValueError(
                f"--robot.cameras must name exactly the cameras {list(CAMERAS)} (as piper_sim records them), got "
                f"{sorted(self.cameras)}. Example: --robot.cameras='{{top: {{type: intelrealsense, "
                f"serial_number_or_name: \"123456789\", width: 640, height: 480, fps: 30}}, ...}}'."
            )
        check_image_size(self.image_height, self.image_width, "--robot.image_height and --robot.image_width")
        check_seed(self.seed, "--robot.seed")
        if self.max_relative_target is not None and not self.max_relative_target > 0:
            raise ValueError(f"--robot.max_relative_target must be > 0 rad (or null), got {self.max_relative_target}.")
        if len(self.effort_stop) != len(DEFAULT_EFFORT_STOP) or not all(v > 0 for v in self.effort_stop):
            raise ValueError(f"--robot.effort_stop needs {len(DEFAULT_EFFORT_STOP)} positive values (joints 1-6 in "
                             f"N·m, gripper in N), got {self.effort_stop}.")
        for name in ("feedback_timeout_s", "connect_timeout_s", "move_time_s", "emulated_feedback_hz"):
            if not getattr(self, name) > 0:
                raise ValueError(f"--robot.{name} must be > 0, got {getattr(self, name)}.")
        if not 1 <= self.speed_percent <= 100:
            raise ValueError(f"--robot.speed_percent must be within 1..100, got {self.speed_percent}.")
        if not 0 <= self.gripper_effort <= 5:
            raise ValueError(f"--robot.gripper_effort must be within 0..5 N·m, got {self.gripper_effort}.")

    @property
    def emulated(self) -> bool:
        return self.can_interface == VIRTUAL_INTERFACE

    @property
    def camera_names(self) -> list[str]:
        return list(CAMERAS)

    @property
    def channels(self) -> dict[str, str]:
        return {"left": self.left_can, "right": self.right_can}
