"""Configuration of the small flow-matching base policy (LeRobot policy type ``flow_base``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_imagine.dataset_keys import OBS_TORQUE

from ..common import selected_cameras


@PreTrainedConfig.register_subclass("flow_base")
@dataclass
class FlowBaseConfig(PreTrainedConfig):
    """A π0-shaped flow-matching policy small enough for two CPU cores.

    Like π0 it maps an observation and a noise chunk ε ~ N(0, I) of shape
    (chunk_size, action_dim) to an action chunk by Euler-integrating a learned velocity
    field from t = 1 (noise) to t = 0 (actions), and like π0 the observation part (the
    "prefix") is computed once and shared by every denoising step and every noise.  It is
    the project's default frozen base for Imagine-RL on a CPU.

    Fields a user changes:
        chunk_size: H_a, actions predicted per query (30 in the paper).
        n_action_steps: H_q, actions executed per query (10 in the paper).
        num_inference_steps: Euler steps from noise to actions (10, as π0).
        image_size: camera images are resized to this square size.
        camera_keys: the image features used (default: every image feature).
        image_grid: each camera becomes image_grid × image_grid tokens.  Small cues (a
            button's colour, a hole's rim) survive only in fine grids: 8 at 64² images.
        optimizer_lr: the peak learning rate of the warm-up + cosine schedule
            (``scheduler_*``), which LeRobot fits to the run's ``--steps``.

    Torque awareness, as TA-VLA (Zhang et al. 2025) does it (all off by default: the plain
    flow_base reads no torque, and its checkpoints are those of earlier versions):
        torque_history: frames of ``observation.torque`` up to and including the current
            one, ``torque_stride`` frames apart, that an MLP summarizes into ONE token in
            the action expert's self-attention sequence (TA-VLA's finding: torque goes to
            the decoder, and its history as one token).  0: no torque input.
        torque_stride: frames between two history frames (at 30 Hz, stride 5 with 4 frames
            covers the last half second).
        torque_prediction_weight: weight of an auxiliary loss in which the action expert
            predicts the torque the executed part of the chunk leads to, τ_{t+H_q} (the
            effort the next query will read), from the token of the last executed action
            a_{t+H_q-1}: one more frame per training sample, a Linear head, MSE in
            normalized units next to the flow loss (logged as ``torque_mse``).  0: no head.

    The torque frames reach training through LeRobot's observation delta indices
    (:attr:`observation_delta_indices`), which LeRobot applies to every ``observation.*``
    key: each extra frame costs the data loader one more image per camera, while the
    model still encodes only the current frame's images and state.  At acting time the
    policy keeps the history itself (see ``FlowBasePolicy.select_action``).

    Sizes: a small CNN per camera (shared weights, a grid of tokens per camera plus a
    learned camera embedding), one state token, and an action expert of ``expert_depth``
    transformer-decoder layers of width ``dim`` whose action tokens attend to each other
    and to the observation tokens.
    """

    chunk_size: int = 30
    n_action_steps: int = 10
    num_inference_steps: int = 10
    image_size: int = 64
    camera_keys: list[str] | None = None
    image_grid: int = 8

    cnn_channels: list[int] = field(default_factory=lambda: [16, 32, 64])
    dim: int = 64
    expert_depth: int = 2
    heads: int = 4
    mlp_ratio: int = 2
    dropout: float = 0.0
    # Flow-matching time distribution of π0: t = scale * Beta(alpha, beta) + offset.
    time_beta_alpha: float = 1.5
    time_beta_beta: float = 1.0
    time_scale: float = 0.999
    time_offset: float = 0.001

    torque_history: int = 0
    torque_stride: int = 1
    torque_prediction_weight: float = 0.0

    optimizer_lr: float = 1e-3
    optimizer_weight_decay: float = 1e-4
    optimizer_grad_clip_norm: float = 1.0
    # π0's schedule: linear warm-up, then cosine decay to scheduler_decay_lr.  LeRobot
    # shrinks both lengths in proportion when a run has fewer than scheduler_decay_steps.
    scheduler_warmup_steps: int = 3_000
    scheduler_decay_steps: int = 100_000
    scheduler_decay_lr: float = 1e-5

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )

    def __post_init__(self):
        super().__post_init__()
        if not 1 <= self.n_action_steps <= self.chunk_size:
            raise ValueError(
                f"n_action_steps must be between 1 and chunk_size {self.chunk_size}, got {self.n_action_steps}."
            )
        if self.dim % self.heads:
            raise ValueError(f"dim {self.dim} must be divisible by heads {self.heads}.")
        if self.num_inference_steps < 1:
            raise ValueError(f"num_inference_steps must be positive, got {self.num_inference_steps}.")
        if self.torque_history < 0 or self.torque_stride < 1:
            raise ValueError(f"torque_history must be at least 0 and torque_stride at least 1, got "
                             f"{self.torque_history} and {self.torque_stride}.")
        if not self.torque_prediction_weight >= 0:
            raise ValueError(f"torque_prediction_weight must be at least 0, got {self.torque_prediction_weight}.")

    @property
    def cameras(self) -> list[str]:
        return selected_cameras(self)

    @property
    def action_dim(self) -> int:
        return self.output_features[ACTION].shape[0]

    @property
    def state_dim(self) -> int:
        return self.input_features[OBS_STATE].shape[0]

    @property
    def torque_dim(self) -> int:
        return self.input_features[OBS_TORQUE].shape[0]

    @property
    def reads_torque(self) -> bool:
        """Whether the policy reads ``observation.torque``: as input or as a target."""
        return self.torque_history > 0 or self.torque_prediction_weight > 0

    @property
    def torque_history_deltas(self) -> list[int]:
        """Frame offsets of the torque history, oldest first, the current frame (0) last."""
        return [-k * self.torque_stride for k in reversed(range(self.torque_history))]

    def validate_features(self) -> None:
        images = [k for k, ft in self.input_features.items() if ft.type is FeatureType.VISUAL]
        missing = [k for k in self.cameras if k not in images]
        if missing or not self.cameras:
            raise ValueError(f"flow_base camera feature(s) {missing or '(none)'} not among the images {images}.")
        for key, features in ((OBS_STATE, self.input_features), (ACTION, self.output_features)):
            if key not in features:
                raise ValueError(f"flow_base needs the feature '{key}'; got {sorted(features)}.")
        if self.reads_torque and OBS_TORQUE not in self.input_features:
            raise ValueError(f"flow_base with torque_history {self.torque_history} and torque_prediction_weight "
                             f"{self.torque_prediction_weight} needs the feature '{OBS_TORQUE}' (record with "
                             f"`lerobot-imagine record`); got {sorted(self.input_features)}.")

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        return CosineDecayWithWarmupSchedulerConfig(
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
            peak_lr=self.optimizer_lr,
            decay_lr=self.scheduler_decay_lr,
        )

    @property
    def observation_delta_indices(self) -> list[int] | None:
        """None for the plain flow_base (single frames); with torque, the history's offsets
        (or just 0), then H_q when the auxiliary target τ_{t+H_q} is predicted."""
        if not self.reads_torque:
            return None
        future = [self.n_action_steps] if self.torque_prediction_weight > 0 else []
        return (self.torque_history_deltas or [0]) + future

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None
