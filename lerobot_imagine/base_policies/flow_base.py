"""Adapter of the project's small flow-matching base policy (``flow_base``)."""

from __future__ import annotations

from torch import Tensor

from lerobot_imagine.policies.flow_base import ObservationPrefix

from .frozen import FrozenNoiseSteerablePolicy


class FlowBaseNoisePolicy(FrozenNoiseSteerablePolicy):
    policy_type = "flow_base"

    def _encode(self, batch) -> ObservationPrefix:
        return self.policy.encode_prefix(batch)

    def _prefix_batch_size(self, prefix: ObservationPrefix) -> int:
        return prefix.batch_size

    def _repeat_prefix(self, prefix: ObservationPrefix, repeats: int) -> ObservationPrefix:
        return prefix.repeat_interleave(repeats)

    def _denoise(self, prefix: ObservationPrefix, noise: Tensor) -> Tensor:
        return self.policy.sample_actions(prefix, noise)
