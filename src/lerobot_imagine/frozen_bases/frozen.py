"""The one interface Imagine-RL uses to reach a base policy: ā = π(o, ε) (paper Eq. 1).

A :class:`FrozenNoiseSteerablePolicy` wraps a trained LeRobot policy together with its
pre- and post-processors.  It is frozen (eval mode, ``requires_grad=False``, decoding under
``torch.no_grad``) and deterministic: the same observation and noise give the same chunk.

    prefix = base.encode(observation)          # the observation part, computed once
    chunks = base.decode_prefix(prefix, noise)  # noise (B, H_a, A) or (B, K, H_a, A)
    chunks = base.decode(observation, noise)    # both at once
    phi = base.prefix_features(prefix)          # (B, feature_dim): the base's view of o

``prefix_features`` is a fixed-size summary of the base's own observation encoding (for
``flow_base`` its camera tokens pooled to a coarse grid plus its state token; for the VLAs
the VLM's prefix output averaged over its tokens, the input DSRL's real-robot critic
reads).  It is frozen, so an RL critic can read it from a table computed once per
observation instead of training image encoders at every gradient step.

``observation`` is a LeRobot observation batch (``observation.images.<camera>`` as
(B, 3, H, W) floats in [0, 1], ``observation.state`` (B, S), and ``task`` (a list of B
strings) for language-conditioned policies), unnormalized, as ``lerobot-eval`` builds it.
Noise is in the policy's own (normalized) action space and has ``noise_shape`` =
(H_a, A), A being the robot's action dimension; the chunk comes back unnormalized, in
robot units.  Any padding the model needs beyond A (π0's ``max_action_dim``) is the
adapter's business: a fixed N(0, 1) draw, seeded once, so decoding stays deterministic.

With K noises per observation (B, K, H_a, A), the prefix is encoded once and shared by
the K denoising passes; this is what makes an RL gradient step affordable.
"""

from __future__ import annotations

import abc
from typing import Any

import torch
from lerobot.utils.constants import ACTION
from torch import Tensor


class FrozenNoiseSteerablePolicy(abc.ABC):
    """A trained policy steered only through its initial noise (see the module docstring)."""

    #: The LeRobot policy type this adapter serves (``pi0``, ``flow_base``, ...).
    policy_type: str

    def __init__(self, policy, preprocessor, postprocessor):
        self.policy = policy.eval()
        self.policy.requires_grad_(False)
        self.preprocessor, self.postprocessor = preprocessor, postprocessor
        self.config = policy.config
        self.device = next(policy.parameters()).device

    # ---- what the actor sees -------------------------------------------------------------
    @property
    def chunk_size(self) -> int:
        """H_a: actions per decoded chunk."""
        return self.config.chunk_size

    @property
    def n_action_steps(self) -> int:
        """H_q: actions the base itself would execute per query."""
        return self.config.n_action_steps

    @property
    def action_dim(self) -> int:
        return self.config.output_features[ACTION].shape[0]

    @property
    def noise_shape(self) -> tuple[int, int]:
        return (self.chunk_size, self.action_dim)

    def sample_noise(self, *batch_shape: int, generator: torch.Generator | None = None) -> Tensor:
        """ε ~ N(0, I) of shape (*batch_shape, H_a, A)."""
        return torch.randn(*batch_shape, *self.noise_shape, generator=generator).to(self.device)

    # ---- decoding --------------------------------------------------------------------------
    @torch.no_grad()
    def encode(self, observation: dict[str, Any]) -> Any:
        """Preprocess an observation batch and compute the model's observation prefix."""
        return self._encode(self.preprocessor(dict(observation)))

    @torch.no_grad()
    def decode_prefix(self, prefix: Any, noise: Tensor) -> Tensor:
        """Action chunks for an encoded prefix: noise (B, H_a, A) → (B, H_a, A), or
        (B, K, H_a, A) → (B, K, H_a, A) with the prefix shared by the K noises."""
        batch = self._prefix_batch_size(prefix)
        noise = self.check_noise(noise, batch)
        k = noise.shape[1] if noise.dim() == 4 else 1
        if k > 1:
            prefix = self._repeat_prefix(prefix, k)
        normalized = self._denoise(prefix, noise.reshape(batch * k, *self.noise_shape).to(self.device))
        chunks = self.postprocessor(normalized[..., : self.action_dim])
        return chunks.reshape(*noise.shape[:-2], self.chunk_size, self.action_dim)

    def decode(self, observation: dict[str, Any], noise: Tensor) -> Tensor:
        return self.decode_prefix(self.encode(observation), noise)

    # ---- the base's view of the observation ---------------------------------------------
    @property
    @abc.abstractmethod
    def feature_dim(self) -> int:
        """Size of :meth:`prefix_features`."""

    @torch.no_grad()
    def prefix_features(self, prefix: Any) -> Tensor:
        """φ(o) (B, feature_dim) of an encoded prefix (see the module docstring)."""
        return self._prefix_features(prefix).float()

    def observation_features(self, observation: dict[str, Any]) -> Tensor:
        return self.prefix_features(self.encode(observation))

    def check_noise(self, noise: Tensor, batch: int) -> Tensor:
        """Refuse noise of the wrong type, dtype or shape, saying what was expected."""
        expected = f"({batch}, {self.chunk_size}, {self.action_dim}) or ({batch}, K, {self.chunk_size}, {self.action_dim})"
        if not isinstance(noise, Tensor):
            raise TypeError(f"noise must be a torch.Tensor of shape {expected}, got {type(noise).__name__}.")
        if noise.dtype not in (torch.float32, torch.float64, torch.float16, torch.bfloat16):
            raise TypeError(f"noise must be a floating-point tensor, got dtype {noise.dtype}.")
        if noise.dim() not in (3, 4) or noise.shape[0] != batch or tuple(noise.shape[-2:]) != self.noise_shape:
            raise ValueError(f"{self.policy_type} noise must have shape {expected}, got {tuple(noise.shape)}.")
        if not torch.isfinite(noise).all():
            raise ValueError("noise contains NaN or infinite values.")
        return noise.float()

    # ---- what an adapter implements --------------------------------------------------------
    @abc.abstractmethod
    def _encode(self, batch: dict[str, Any]) -> Any:
        """The model's observation prefix of a preprocessed batch."""

    @abc.abstractmethod
    def _prefix_batch_size(self, prefix: Any) -> int: ...

    @abc.abstractmethod
    def _prefix_features(self, prefix: Any) -> Tensor:
        """φ(o) (B, feature_dim) from a prefix as :meth:`_encode` returns it."""

    @abc.abstractmethod
    def _repeat_prefix(self, prefix: Any, repeats: int) -> Any:
        """Each row repeated ``repeats`` times in place (row b → rows b·K .. b·K + K − 1)."""

    @abc.abstractmethod
    def _denoise(self, prefix: Any, noise: Tensor) -> Tensor:
        """Normalized action chunks (N, H_a, ≥A) from noise (N, H_a, A) and a prefix of N rows."""
