"""Configuration of Imagine-RL (LeRobot policy type ``imagine_rl``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamConfig
from lerobot.utils.constants import OBS_STATE

from ..common import identity_normalization, selected_cameras


#: o_{t+1} of a replay-buffer transition is stored under ``observation.next.*``
#: (``observation.next.images.top``, ``observation.next.state``): LeRobot's batch converter
#: keeps every ``observation.*`` key, in fresh and in reloaded processors alike.
NEXT_OBSERVATION_PREFIX = "observation.next."


def next_observation_key(key: str) -> str:
    """The buffer column of o_{t+1} for the o_t column ``key`` (``observation.state`` →
    ``observation.next.state``)."""
    if not key.startswith("observation."):
        raise ValueError(f"{key!r} is not an observation key.")
    return NEXT_OBSERVATION_PREFIX + key.removeprefix("observation.")


@PreTrainedConfig.register_subclass("imagine_rl")
@dataclass
class ImagineRLConfig(PreTrainedConfig):
    """Noise-space SAC over a frozen base policy, with a world-model-augmented action
    critic (paper Algorithm 1, Eqs. 1-9).

    Fields a user changes:
        base_policy_path: the frozen base (``flow_base``, ``pi0``, ``pi05``, ``smolvla``):
            a training run folder, a ``pretrained_model`` folder or a hub id.
        world_model_path: the frozen VTLWM checkpoint (unused with use_world_model=false).
        world_model_inputs_path: ``<buffer>/world_model_inputs.safetensors``.
        use_world_model: false is the DSRL baseline: the action critic sees only the current
            image, state and action; everything else is identical.
        noise_parameterization: ``full_chunk``, ``knots`` (with ``noise_knots``) or
            ``repeated_row``; noise_bound: the actor's tanh bound on w.
        num_critics: the action-critic ensemble (10), whose mean is the TD target (Eq. 2).
        discount: per control step (0.999); a transition spans n_action_steps = H_q steps,
            so the TD target uses discount ** H_q.

    Rewards are the collector's (``lerobot_imagine.rl.QueryRewards``): they are stored in the
    replay buffer with each transition.

    Learning rates (paper): actor 5e-5, critic encoders 1e-4, critic head and fusion
    3e-4; the temperature uses the head rate.  Target critic: Polyak with ``tau``.
    """

    base_policy_path: str | None = None
    world_model_path: str | None = None
    use_world_model: bool = True
    #: The buffer's precomputed world-model inputs (``lerobot-imagine prepare-buffer``),
    #: read by each batch's ``index`` when the batch does not carry ``wm.*`` itself.
    world_model_inputs_path: str | None = None

    #: H_a, A and H_q of the base (checked against it when it is loaded).
    chunk_size: int = 30
    action_dim: int = 14
    n_action_steps: int = 10
    noise_parameterization: str = "full_chunk"
    noise_knots: int = 4
    noise_bound: float = 1.5

    camera_keys: list[str] | None = None
    image_size: int = 64
    feature_dim: int = 256
    num_critics: int = 10
    attention_width: int = 256
    attention_heads: int = 4
    attention_head_dim: int = 64
    head_hidden: int = 256
    #: H_f, and the frozen VTLWM's sizes (checked against it when it is loaded).
    world_model_horizon: int = 10
    world_model_history: int = 15
    world_model_embed_dim: int = 192
    world_model_torque_dim: int = 14
    confidence_beta: float = 1.0
    confidence_alpha_min: float = 0.05
    confidence_eps: float = 1e-6

    discount: float = 0.999
    tau: float = 0.005
    initial_temperature: float = 0.1
    target_entropy: float = 0.0
    actor_lr: float = 5e-5
    critic_encoder_lr: float = 1e-4
    critic_lr: float = 3e-4

    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=identity_normalization)

    def __post_init__(self):
        super().__post_init__()
        if self.attention_width != self.attention_heads * self.attention_head_dim:
            raise ValueError(f"attention_width {self.attention_width} must equal attention_heads × attention_head_dim "
                             f"({self.attention_heads} × {self.attention_head_dim}).")
        if self.noise_bound <= 0:
            raise ValueError(f"noise_bound must be positive, got {self.noise_bound}.")

    @property
    def chunk_discount(self) -> float:
        """γ^{H_q}: the discount of one transition (one VLA query)."""
        return self.discount ** self.n_action_steps

    @property
    def cameras(self) -> list[str]:
        return selected_cameras(self)

    @property
    def state_dim(self) -> int:
        return self.input_features[OBS_STATE].shape[0]

    def validate_features(self) -> None:
        # A replay buffer also holds o_{t+1} (``observation.next.*``): it is read from the
        # batch, not a policy input.
        self.input_features = {k: v for k, v in self.input_features.items()
                               if not k.startswith((NEXT_OBSERVATION_PREFIX, "next."))}
        if OBS_STATE not in self.input_features or not self.cameras:
            raise ValueError(f"imagine_rl needs '{OBS_STATE}' and at least one camera; got {sorted(self.input_features)}.")

    def get_optimizer_preset(self) -> AdamConfig:
        # No gradient clipping, as SAC: LeRobot clips the norm over all parameters at once,
        # and the temperature's gradient (|log π| of a 420-d Gaussian, hundreds) would then
        # scale every critic's and the actor's step down by the same factor.
        return AdamConfig(lr=self.critic_lr, grad_clip_norm=0.0)

    def get_scheduler_preset(self) -> None:
        return None

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None
