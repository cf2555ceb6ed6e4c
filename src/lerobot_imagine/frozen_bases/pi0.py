"""Adapters of LeRobot's π0 (``pi0``) and π0.5 (``pi05``): the PaliGemma prefix KV cache is
computed once per observation and shared by the K suffix denoising passes."""

from __future__ import annotations

import torch
from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from torch import Tensor

from .vla import CachedPrefix, VLANoisePolicy, mean_over_valid_tokens


class PaliGemmaNoisePolicy(VLANoisePolicy):
    """The prefix pass π0 and π0.5 share (``sample_actions`` up to the Euler loop)."""

    @property
    def num_inference_steps(self) -> int:
        return self.config.num_inference_steps

    @property
    def feature_dim(self) -> int:
        return self.policy.model.paligemma_with_expert.paligemma.config.text_config.hidden_size

    def _paligemma_prefix(self, batch) -> tuple[object, Tensor, Tensor]:
        model = self.policy.model
        images, img_masks = self.policy._preprocess_images(batch)
        tokens, masks = batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
        embeddings, pad_masks, att_masks = model.embed_prefix(images, img_masks, tokens, masks)
        att_4d = prepare_attention_masks_4d(make_att_2d_masks(pad_masks, att_masks))
        model.paligemma_with_expert.paligemma.model.language_model.config._attn_implementation = "eager"  # noqa: SLF001
        (prefix_output, _), past_key_values = model.paligemma_with_expert.forward(
            attention_mask=att_4d,
            position_ids=torch.cumsum(pad_masks, dim=1) - 1,
            past_key_values=None,
            inputs_embeds=[embeddings, None],
            use_cache=True,
        )
        return past_key_values, pad_masks, mean_over_valid_tokens(prefix_output, pad_masks)


class Pi0NoisePolicy(PaliGemmaNoisePolicy):
    """LeRobot's ``pi0``: the state enters the action expert's suffix."""

    policy_type = "pi0"

    def _encode(self, batch) -> CachedPrefix:
        past_key_values, pad_masks, features = self._paligemma_prefix(batch)
        return CachedPrefix(past_key_values, pad_masks, self.policy.prepare_state(batch), features)

    def _velocity(self, prefix: CachedPrefix, x_t: Tensor, t: Tensor) -> Tensor:
        return self.policy.model.denoise_step(prefix.state, prefix.pad_masks, prefix.past_key_values, x_t, t)


class Pi05NoisePolicy(PaliGemmaNoisePolicy):
    """LeRobot's ``pi05``: the state is tokenized into the prompt, so the prefix holds it."""

    policy_type = "pi05"

    def _encode(self, batch) -> CachedPrefix:
        past_key_values, pad_masks, features = self._paligemma_prefix(batch)
        return CachedPrefix(past_key_values, pad_masks, features=features)

    def _velocity(self, prefix: CachedPrefix, x_t: Tensor, t: Tensor) -> Tensor:
        return self.policy.model.denoise_step(prefix.pad_masks, prefix.past_key_values, x_t, t)
