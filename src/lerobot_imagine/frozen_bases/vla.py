"""What the VLA adapters (π0, π0.5, SmolVLA) share: a cached VLM prefix repeated for K
noises, and Euler integration over noise padded to the model's ``max_action_dim``.

These models denoise ``max_action_dim`` (32) action columns; the robot has fewer.  The
actor's noise covers the robot's A columns and the other ``max_action_dim − A`` get a fixed
N(0, 1) draw, seeded once and the same for every query, so the base still sees noise from
its training distribution and decoding stays a deterministic function of the actor's noise.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import torch
from lerobot.policies.common.flow_matching import euler_integrate
from lerobot.policies.common.vla_utils import clone_past_key_values
from torch import Tensor

from .frozen import FrozenNoiseSteerablePolicy


@dataclass
class CachedPrefix:
    """The VLM's key/value cache over the prefix tokens, their padding mask, (π0 only) the
    padded proprioceptive state that enters the action expert's suffix, and the VLM's
    output averaged over the valid prefix tokens (B, width; dropped when rows are repeated)."""

    past_key_values: object
    pad_masks: Tensor
    state: Tensor | None = None
    features: Tensor | None = None

    def repeat_interleave(self, repeats: int) -> CachedPrefix:
        cache = clone_past_key_values(self.past_key_values)
        cache.batch_repeat_interleave(repeats)
        state = None if self.state is None else self.state.repeat_interleave(repeats, 0)
        return CachedPrefix(cache, self.pad_masks.repeat_interleave(repeats, 0), state)


def mean_over_valid_tokens(hidden: Tensor, pad_masks: Tensor) -> Tensor:
    """(B, L, D) hidden states averaged over the tokens where ``pad_masks`` (B, L) is true."""
    weights = pad_masks.to(hidden.dtype).unsqueeze(-1)
    return (hidden * weights).sum(1) / weights.sum(1).clamp(min=1)


class VLANoisePolicy(FrozenNoiseSteerablePolicy):
    def __init__(self, policy, preprocessor, postprocessor, padding_seed: int = 0):
        super().__init__(policy, preprocessor, postprocessor)
        padded = self.config.max_action_dim - self.action_dim
        if padded < 0:
            raise ValueError(
                f"action_dim {self.action_dim} exceeds the model's max_action_dim {self.config.max_action_dim}."
            )
        generator = torch.Generator().manual_seed(padding_seed)
        self.padding_noise = torch.randn(self.chunk_size, padded, generator=generator).to(self.device)

    @property
    @abc.abstractmethod
    def num_inference_steps(self) -> int: ...

    @abc.abstractmethod
    def _velocity(self, prefix: CachedPrefix, x_t: Tensor, t: Tensor) -> Tensor:
        """The model's denoising step: velocity (N, H_a, max_action_dim) at flow time t (N,)."""

    def _prefix_batch_size(self, prefix: CachedPrefix) -> int:
        return prefix.pad_masks.shape[0]

    def _prefix_features(self, prefix: CachedPrefix) -> Tensor:
        return prefix.features

    def _repeat_prefix(self, prefix: CachedPrefix, repeats: int) -> CachedPrefix:
        return prefix.repeat_interleave(repeats)

    def _denoise(self, prefix: CachedPrefix, noise: Tensor) -> Tensor:
        x_1 = torch.cat([noise, self.padding_noise.expand(noise.shape[0], -1, -1)], dim=-1)
        return euler_integrate(lambda x_t, t: self._velocity(prefix, x_t, t), x_1, self.num_inference_steps)
