"""Adapter of the project's small flow-matching base policy (``flow_base``).

The policy hands its own prefix object through (``FlowBasePolicy.encode_prefix`` makes an
``Any``, ``sample_actions`` and the adapter read it), so this module needs
nothing of ``lerobot_imagine.policies.flow_base`` but the policy it is given; the LeRobot
policy factory loads that policy by its type name (:mod:`.loading`)."""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from .frozen import FrozenNoiseSteerablePolicy

#: φ(o) pools each camera's token grid to FEATURE_GRID × FEATURE_GRID cells (where things
#: are in the image), then appends the state token.
FEATURE_GRID = 2


class FlowBaseNoisePolicy(FrozenNoiseSteerablePolicy):
    """A plain ``flow_base`` (``torque_history`` 0; its auxiliary torque head, if any, is
    unused at decoding).  A torque-aware one is refused: it keeps its torque history across
    ``select_action`` calls, state that ``encode(observation)`` of one frame cannot carry."""

    policy_type = "flow_base"

    def __init__(self, policy, preprocessor, postprocessor):
        if policy.config.torque_history > 0:
            raise ValueError(f"This flow_base has torque_history={policy.config.torque_history} (a TA-VLA-style "
                             f"torque-aware base, which keeps a torque history across select_action calls); a frozen "
                             f"RL base must encode each observation from its single frame. Supported: flow_base with "
                             f"torque_history=0 (any torque_prediction_weight), pi0, pi05, smolvla. The torque-aware "
                             f"base runs in lerobot-eval (--policy.path=...).")
        super().__init__(policy, preprocessor, postprocessor)

    @property
    def feature_dim(self) -> int:
        return (len(self.config.cameras) * FEATURE_GRID ** 2 + 1) * self.config.dim

    # ``prefix`` below is the policy's ObservationPrefix: per-layer keys and values, and the
    # prefix tokens (B, cameras · grid² + 1, dim).
    def _prefix_features(self, prefix: Any) -> Tensor:
        tokens = prefix.tokens
        cameras, grid, dim = len(self.config.cameras), self.config.image_grid, self.config.dim
        views = tokens[:, : cameras * grid * grid].reshape(-1, cameras, grid, grid, dim)
        cells = F.adaptive_avg_pool2d(views.permute(0, 1, 4, 2, 3).flatten(0, 1), FEATURE_GRID)
        return torch.cat([cells.reshape(tokens.shape[0], -1), tokens[:, -1]], dim=-1)

    def _encode(self, batch) -> Any:
        return self.policy.encode_prefix(batch)

    def _prefix_batch_size(self, prefix: Any) -> int:
        return prefix.batch_size

    def _repeat_prefix(self, prefix: Any, repeats: int) -> Any:
        return prefix.repeat_interleave(repeats)

    def _denoise(self, prefix: Any, noise: Tensor) -> Tensor:
        return self.policy.sample_actions(prefix, noise)
