"""Configuration of VTLWM, the visual–torque latent world model (LeRobot policy type ``vtlwm``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig

from lerobot_imagine.dataset_keys import OBS_TORQUE

from ..common import identity_normalization, selected_cameras

#: H_f, the future positions the world model imagines for the critic (10 in the paper).  The
#: one default of the VTLWM's ``horizon``, the critic's ``world_model_horizon`` and the replay
#: buffer's world-model inputs, which are checked against each other.
FUTURE_HORIZON = 10
#: The two ways ``forward`` reads a training batch (``VTLWMConfig.training_pass``).
TRAINING_PASSES = ("window", "sequence")


@PreTrainedConfig.register_subclass("vtlwm")
@dataclass
class VTLWMConfig(PreTrainedConfig):
    """VTLWM (paper Eqs. 5-7): predicts the next latent state x = [z, τ̂] from H past
    state–action pairs, with no pixel reconstruction.

    Fields a user changes:
        history: H, the predictor's context (15 in the paper).
        horizon: H_f, how many steps ``rollout`` imagines (10 in the paper).
        camera_keys: the image features fused into z (default: every image feature).
        image_size: images are resized to this square size before the encoder.
        lambda_torque, lambda_sigreg: weights of the torque and SIGReg terms of Eq. 7.

    Sizes (ViT-Tiny encoder by default: patch 16, width 192 = D_z, depth 12, 3 heads):
        embed_dim is D_z; the torque dimension D_τ comes from the dataset (14 for PIPER).
        predictor_*: the causal transformer, with actions injected in every block (AdaLN-zero).

    Training windows: every ``observation.*`` key is read at frames 0..H (H + 1 frames)
    and ``action`` at 0..H-1; the predictor sees frames 0..H-1 and is taught frames 1..H.

    How a batch is read (the loss is the same function of the windows either way):
        training_pass: ``"window"`` (default): a batch holds ``batch_size`` windows of H + 1
            frames, each encoded on its own.  ``"sequence"``: a batch holds segments of
            ``segment_length`` consecutive frames; every frame of a segment is encoded once,
            and the predictor runs on each of the segment's ``segment_length - H`` windows
            whose first frame is in the episode.  The loss is that of the window pass over
            those windows (each window's H predictions, every term counted per predicted
            step, SIGReg and BatchNorm over each window's frames), so the two passes give the
            same loss and gradients on the same windows; a segment makes ``segment_length - H``
            windows' predictions for the encoder cost of ``segment_length`` frames.
        segment_length: frames per segment in the sequence pass (at least H + 1; H + 1 is
            the window pass).  The segment is read from ``segment_length - H - 1`` frames
            before the sampled frame to H after it, so over an epoch every window of every
            episode is used ``segment_length - H`` times, as often as any other.

    Normalization happens inside the model (torque and action by the dataset's mean and
    std, saved with the checkpoint), so the frozen-inference API takes raw values.
    """

    history: int = 15
    horizon: int = FUTURE_HORIZON
    camera_keys: list[str] | None = None
    image_size: int = 128
    training_pass: str = "window"
    segment_length: int = 64

    patch_size: int = 16
    embed_dim: int = 192
    encoder_depth: int = 12
    encoder_heads: int = 3
    predictor_dim: int = 384
    predictor_depth: int = 6
    predictor_heads: int = 6
    action_embed_dim: int = 192
    dropout: float = 0.0

    lambda_torque: float = 1.0
    lambda_sigreg: float = 0.09
    sigreg_projections: int = 1024
    sigreg_knots: int = 17

    optimizer_lr: float = 3e-4
    optimizer_weight_decay: float = 1e-3
    optimizer_grad_clip_norm: float = 1.0

    # Normalization is done by the model itself (see the docstring); the processor only
    # batches and moves tensors.
    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=identity_normalization)

    def __post_init__(self):
        super().__post_init__()
        if self.embed_dim % self.encoder_heads or self.predictor_dim % self.predictor_heads:
            raise ValueError("embed_dim / predictor_dim must be divisible by their number of heads.")
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} must be a multiple of patch_size {self.patch_size}.")
        if self.horizon < 1 or self.history < 2:
            raise ValueError("history must be >= 2 and horizon >= 1.")
        if self.training_pass not in TRAINING_PASSES:
            raise ValueError(f"training_pass must be one of {TRAINING_PASSES}, got {self.training_pass!r}.")
        if self.segment_length < self.history + 1:
            raise ValueError(f"segment_length {self.segment_length} must be at least history + 1 = "
                             f"{self.history + 1} (one window).")

    @property
    def cameras(self) -> list[str]:
        return selected_cameras(self)

    @property
    def torque_dim(self) -> int:
        return self.input_features[OBS_TORQUE].shape[0]

    @property
    def action_dim(self) -> int:
        return self.output_features["action"].shape[0]

    def validate_features(self) -> None:
        if OBS_TORQUE not in self.input_features:
            raise ValueError(
                f"VTLWM needs the dataset feature '{OBS_TORQUE}' (actuator efforts); the dataset has "
                f"{sorted(self.input_features)}. Record with `lerobot-imagine record`."
            )
        images = [k for k, ft in self.input_features.items() if ft.type is FeatureType.VISUAL]
        missing = [k for k in self.cameras if k not in images]
        if missing or not self.cameras:
            raise ValueError(f"VTLWM camera feature(s) {missing or '(none)'} not in the dataset's images {images}.")
        if "action" not in self.output_features:
            raise ValueError("VTLWM needs the dataset feature 'action'.")

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> None:
        return None

    @property
    def frames_per_sample(self) -> int:
        """Frames of one training sample: a window (H + 1) or a segment (``segment_length``)."""
        return self.segment_length if self.training_pass == "sequence" else self.history + 1

    @property
    def observation_delta_indices(self) -> list[int]:
        first = self.history + 1 - self.frames_per_sample  # the sampled frame starts the last window
        return list(range(first, self.history + 1))

    @property
    def action_delta_indices(self) -> list[int]:
        return self.observation_delta_indices[:-1]

    @property
    def reward_delta_indices(self) -> None:
        return None
