"""LeRobot env type ``piper``: ``lerobot-eval --env.type=piper --env.task=PressButton-v0``."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from lerobot_imagine.dataset_keys import OBS_TORQUE

from .piper_env import CAMERAS
from .scene import CONTROL_HZ
from .tasks import make_task


@EnvConfig.register_subclass("piper")
@dataclass
class PiperEnvConfig(EnvConfig):
    """The dual-arm PIPER simulator as a LeRobot environment.

    Fields a user changes:
        task: ``SocketPlugIn``, ``PressButton``, ``USBPlugIn`` or ``PegInHole`` (``-v0`` optional).
        cameras: which of ``left_wrist``, ``right_wrist``, ``top`` are observed (and rendered).
        observation_height / observation_width: camera image size (128 × 128 in the paper).
        episode_length: time-out in control steps; ``None`` keeps the task's own length.

    Policies see ``observation.images.<camera>``, ``observation.state`` (14 joint
    positions), ``observation.torque`` (14 actuator efforts) and send ``action`` (14
    absolute joint targets).
    """

    task: str | None = "PressButton-v0"
    fps: int = CONTROL_HZ
    cameras: list[str] = field(default_factory=lambda: list(CAMERAS))
    observation_height: int = 128
    observation_width: int = 128
    episode_length: int | None = None
    render_mode: str = "rgb_array"
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        make_task(str(self.task))
        unknown = [c for c in self.cameras if c not in CAMERAS]
        if unknown:
            raise ValueError(f"Unknown camera(s) {unknown} for env type 'piper'; choose from {list(CAMERAS)}.")
        if self.observation_height < 1 or self.observation_width < 1:
            raise ValueError(f"--env.observation_height and --env.observation_width must be at least 1 pixel, got "
                             f"{self.observation_height} × {self.observation_width}.")
        if self.episode_length is not None and self.episode_length < 1:
            raise ValueError(f"--env.episode_length must be at least 1 control step (or null for the task's own), "
                             f"got {self.episode_length}.")
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(14,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(14,)),
            "torque": PolicyFeature(type=FeatureType.STATE, shape=(14,)),
        }
        self.features_map = {ACTION: ACTION, "agent_pos": OBS_STATE, "torque": OBS_TORQUE}
        for cam in self.cameras:
            self.features[f"pixels/{cam}"] = PolicyFeature(
                type=FeatureType.VISUAL, shape=(self.observation_height, self.observation_width, 3)
            )
            self.features_map[f"pixels/{cam}"] = f"{OBS_IMAGES}.{cam}"

    @property
    def package_name(self) -> str:
        return "lerobot_imagine.envs"

    @property
    def gym_id(self) -> str:
        return f"piper/{self.task.removesuffix('-v0')}-v0"

    @property
    def gym_kwargs(self) -> dict:
        kwargs = {
            "cameras": list(self.cameras),
            "observation_height": self.observation_height,
            "observation_width": self.observation_width,
            "render_mode": self.render_mode,
        }
        if self.episode_length is not None:
            kwargs["max_episode_steps"] = self.episode_length
        return kwargs
