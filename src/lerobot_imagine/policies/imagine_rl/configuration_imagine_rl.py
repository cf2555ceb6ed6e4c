"""Configuration of Imagine-RL (LeRobot policy type ``imagine_rl``)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamConfig
from lerobot.utils.constants import OBS_STATE

# next_observation_key is defined in dataset_keys; the policy's modules import it from here too.
from lerobot_imagine.dataset_keys import NEXT_OBSERVATION_PREFIX, NEXT_PREFIX, next_observation_key  # noqa: F401
from lerobot_imagine.frozen_bases.noise import (
    DEFAULT_KNOTS,
    DEFAULT_MODES,
    DEFAULT_PARAMETERIZATION,
    NoiseParameterizationConfig,
)

from ..common import identity_normalization, selected_cameras
from ..vtlwm.configuration_vtlwm import FUTURE_HORIZON

OBSERVATION_ENCODERS = ("base_features", "cnn")
ACTION_MODES = ("sample", "mean", "best_of_k")
BEST_OF_K_SOURCES = ("actor", "base")
#: The world model's modalities the critic can read, in the order it reads them: z (the
#: visual latents) and tau (the torque part τ̂ of x = [z, τ̂]).
WORLD_MODEL_MODALITIES = ("z", "tau")
#: Which of each modality's tokens the critic's attention reads (H history, H_f future).
WORLD_MODEL_TOKENS = ("history_and_future", "history", "future")


@dataclass(frozen=True)
class CriticAblation:
    """What the world-model critic reads (the paper's ablations); configs hold it as the
    fields ``confidence_guidance``, ``world_model_modalities`` and ``world_model_tokens``
    (their flags and the checkpoints' ``config.json`` keep those names); :meth:`of` reads
    them.  The defaults are the full critic.  ``modalities`` is kept in the order of
    :data:`WORLD_MODEL_MODALITIES`, whatever the order given."""

    confidence_guidance: bool = True
    modalities: tuple[str, ...] = WORLD_MODEL_MODALITIES
    tokens: str = WORLD_MODEL_TOKENS[0]

    def __post_init__(self):
        given = list(self.modalities)
        if not given or len(set(given)) != len(given) or not set(given) <= set(WORLD_MODEL_MODALITIES):
            raise ValueError(f"world_model_modalities={given}: expected one or more of "
                             f"{list(WORLD_MODEL_MODALITIES)}, each at most once.")
        object.__setattr__(self, "modalities", tuple(m for m in WORLD_MODEL_MODALITIES if m in given))
        if self.tokens not in WORLD_MODEL_TOKENS:
            raise ValueError(f"world_model_tokens must be one of {list(WORLD_MODEL_TOKENS)}, got {self.tokens!r}.")

    @classmethod
    def of(cls, config) -> CriticAblation:
        """The choice of a config with these fields (an object, or a ``config.json`` read as a
        dict; a field it lacks, as in a checkpoint from before the ablations, is the default)."""
        get = config.get if isinstance(config, dict) else lambda key, default: getattr(config, key, default)
        return cls(get("confidence_guidance", cls.confidence_guidance),
                   tuple(get("world_model_modalities", cls.modalities)), get("world_model_tokens", cls.tokens))

    def fields(self) -> dict[str, bool | list[str] | str]:
        """The three config fields, by their names."""
        return {"confidence_guidance": self.confidence_guidance, "world_model_modalities": list(self.modalities),
                "world_model_tokens": self.tokens}

    @property
    def is_full(self) -> bool:
        """Whether this is the full critic (no ablation)."""
        return self == CriticAblation()

    def flags(self, prefix: str = "--") -> list[str]:
        """The fields as command-line flags (each name after ``prefix``), the list as JSON:
        ``lerobot-train --config_path=...`` decodes no other list syntax."""
        return [f"{prefix}confidence_guidance={str(self.confidence_guidance).lower()}",
                f"{prefix}world_model_modalities={json.dumps(list(self.modalities), separators=(',', ':'))}",
                f"{prefix}world_model_tokens={self.tokens}"]

    def __str__(self) -> str:
        return (f"confidence_guidance={str(self.confidence_guidance).lower()}, "
                f"world_model_modalities=[{','.join(self.modalities)}], world_model_tokens={self.tokens}")

    def check_same(self, other: CriticAblation, mine: str, theirs: str) -> None:
        """Refuse ``other`` when the critic reads the world model otherwise, naming both."""
        if self != other:
            raise ValueError(f"World-model critics differ: {mine} has {self}, {theirs} {other}; a critic trained "
                             f"on the one reads other tokens than the other's (use the same confidence_guidance, "
                             f"world_model_modalities and world_model_tokens, or another output folder).")


@PreTrainedConfig.register_subclass("imagine_rl")
@dataclass
class ImagineRLConfig(PreTrainedConfig):
    """Noise-space SAC over a frozen base policy, with a world-model-augmented action
    critic (paper Algorithm 1, Eqs. 1-12).

    Fields a user changes:
        base_policy_path: the frozen base (``flow_base``, ``pi0``, ``pi05``, ``smolvla``):
            a training run folder, a ``pretrained_model`` folder or a hub id.
        world_model_path: the frozen VTLWM checkpoint (unused with use_world_model=false).
        world_model_inputs_path: ``<buffer>/world_model_inputs.safetensors``.
        use_world_model: false is the DSRL baseline: the action critic sees only the current
            image, state and action; everything else is identical.
        noise_parameterization: ``full_chunk``, ``knots`` (with ``noise_knots``),
            ``repeated_row`` or ``steered_subspace`` (with ``noise_modes``: the actor steers
            that many cosine modes per action column, the rest of ε is fresh N(0, I));
            noise_bound: the actor's tanh bound on w.
        observation_encoder: what the critics and the actor read of o: ``base_features``,
            the frozen base's own observation features φ(o) (computed once per observation
            and looked up, so a gradient step trains no image encoder), or ``cnn``, the
            paper's learned CNN over the cameras and the state.  ``base_feature_dim`` is
            φ's size (taken from the base when it is attached).
        num_critics: the action-critic ensemble (10), whose mean is the TD target (Eq. 3).
        discount: per control step (0.997; the paper's 0.999 makes an episode that never
            ends worth about −100 at −1 per query, below the −50 of a severe failure, so a
            critic would prefer knocking the object off the table); a transition spans
            n_action_steps = H_q steps, so the TD target uses discount ** H_q (a batch may
            carry its own ``next.discount``, e.g. γ^{n·H_q} for n-step returns).
        target_entropy: SAC's entropy target; None is −½ per latent dimension (DSRL's
            −dim/2), which a low-dimensional actor can actually reach.
        prior_weight: β ≥ 0, the weight of KL(π_θ(·|o) ‖ N(0, I)) in the actor loss: the
            base's own noise distribution, where the noise critic is distilled (Eq. 4) and
            the base was trained.  0 is the paper's actor; β > 0 lets the actor leave
            N(0, I) only where Q_w gains more than β per nat.
        action_mode: how the policy acts under ``select_action`` (``lerobot-eval``):
            ``sample`` (w ~ π_θ(·|o), as public DSRL code evaluates), ``mean``
            (bound·tanh of the actor's mean) or ``best_of_k``: ``best_of_k`` latents from
            ``best_of_k_source`` (``actor`` samples, or ``base``: w ~ N(0, I), the frozen
            base re-ranked V-GPS-style) decoded with the shared prefix, the action critic's
            ensemble mean picks one.  With the world model the critic reads the VTLWM's
            view of the running episode: acting then loads the world model, which encodes
            every frame (``observation.torque`` included) as the buffer's frames are.
        confidence_guidance, world_model_modalities, world_model_tokens: the paper's ablations
            of the world-model critic (only with use_world_model=true; the defaults are the full
            critic).  ``confidence_guidance=false``: every valid future slot gets α = 1 (no
            attention bias) and ρ = 0, so g^m is constant: the "α ≡ 1" ablation.
            ``world_model_modalities``: which of ``z`` (visual) and ``tau`` (torque) get an
            attention and their g^m in h (``[z]``: no torque branch; the frozen VTLWM still
            reads τ̂ to predict z); kept in the order z, tau.  ``world_model_tokens``:
            ``history_and_future``; ``history`` (the future slots are invalid, and no VTLWM
            rollout is run for candidate chunks; g^m is zero); ``future`` (the history slots
            are invalid; the confidence α_j still compares X^hist with P^prev).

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
    #: How the actor's latent w becomes ε (defaults: ``lerobot_imagine.frozen_bases.noise``).
    noise_parameterization: str = DEFAULT_PARAMETERIZATION
    noise_knots: int = DEFAULT_KNOTS
    noise_modes: int = DEFAULT_MODES
    noise_bound: float = 1.5

    observation_encoder: str = "base_features"
    base_feature_dim: int | None = None
    camera_keys: list[str] | None = None
    image_size: int = 64
    feature_dim: int = 256
    num_critics: int = 10
    attention_width: int = 256
    attention_heads: int = 4
    attention_head_dim: int = 64
    head_hidden: int = 256
    #: H_f, and the frozen VTLWM's sizes (checked against it when it is loaded).
    world_model_horizon: int = FUTURE_HORIZON
    world_model_history: int = 15
    world_model_embed_dim: int = 192
    world_model_torque_dim: int = 14
    confidence_beta: float = 1.0
    confidence_alpha_min: float = 0.05
    confidence_eps: float = 1e-6
    confidence_guidance: bool = True
    world_model_modalities: list[str] = field(default_factory=lambda: list(WORLD_MODEL_MODALITIES))
    world_model_tokens: str = WORLD_MODEL_TOKENS[0]

    discount: float = 0.997
    tau: float = 0.005
    initial_temperature: float = 0.1
    target_entropy: float | None = None
    prior_weight: float = 0.0
    actor_lr: float = 5e-5
    critic_encoder_lr: float = 1e-4
    critic_lr: float = 3e-4

    action_mode: str = "sample"
    best_of_k: int = 8
    best_of_k_source: str = "actor"

    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=identity_normalization)

    def __post_init__(self):
        super().__post_init__()
        if self.attention_width != self.attention_heads * self.attention_head_dim:
            raise ValueError(f"attention_width {self.attention_width} must equal attention_heads × attention_head_dim "
                             f"({self.attention_heads} × {self.attention_head_dim}).")
        if self.noise_bound <= 0:
            raise ValueError(f"noise_bound must be positive, got {self.noise_bound}.")
        self.noise_parameterization_config  # noqa: B018  (refuses an unknown parameterization by name)
        choices = {"observation_encoder": (self.observation_encoder, OBSERVATION_ENCODERS),
                   "action_mode": (self.action_mode, ACTION_MODES),
                   "best_of_k_source": (self.best_of_k_source, BEST_OF_K_SOURCES)}
        for name, (value, allowed) in choices.items():
            if value not in allowed:
                raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}.")
        if self.best_of_k < 1:
            raise ValueError(f"best_of_k must be at least 1, got {self.best_of_k}.")
        if self.prior_weight < 0:
            raise ValueError(f"prior_weight must not be negative, got {self.prior_weight}.")
        ablation = self.critic_ablation  # refuses unknown modalities or tokens by name
        self.world_model_modalities = list(ablation.modalities)
        if not self.use_world_model and not ablation.is_full:
            raise ValueError(f"{ablation} ablates the world-model critic; use_world_model=false (DSRL) has none: "
                             f"leave confidence_guidance, world_model_modalities and world_model_tokens at their "
                             f"defaults.")

    @property
    def noise_parameterization_config(self) -> NoiseParameterizationConfig:
        """``noise_parameterization``, ``noise_knots`` and ``noise_modes`` as one value."""
        return NoiseParameterizationConfig.of(self)

    @property
    def critic_ablation(self) -> CriticAblation:
        """``confidence_guidance``, ``world_model_modalities`` and ``world_model_tokens`` as one value."""
        return CriticAblation.of(self)

    @property
    def chunk_discount(self) -> float:
        """γ^{H_q}: the discount of one transition (one VLA query)."""
        return self.discount ** self.n_action_steps

    def entropy_target(self, latent_dim: int) -> float:
        """SAC's target entropy for a ``latent_dim``-dimensional actor."""
        return -0.5 * latent_dim if self.target_entropy is None else self.target_entropy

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
                               if not k.startswith((NEXT_OBSERVATION_PREFIX, NEXT_PREFIX))}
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
