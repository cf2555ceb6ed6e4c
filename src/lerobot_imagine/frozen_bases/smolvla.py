"""Adapter of LeRobot's SmolVLA (``smolvla``): images, language and state form the prefix,
cached once by the VLM and shared by the K denoising passes of the action expert."""

from __future__ import annotations

import torch
from lerobot.policies.common.vla_utils import make_att_2d_masks
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from torch import Tensor

from .vla import CachedPrefix, VLANoisePolicy, mean_over_valid_tokens


class SmolVLANoisePolicy(VLANoisePolicy):
    policy_type = "smolvla"

    def __init__(self, policy, preprocessor, postprocessor, padding_seed: int = 0):
        if not policy.config.use_cache:
            raise ValueError("SmolVLA must run with use_cache=true to share its prefix across noises.")
        if policy.config.adapt_to_pi_aloha:
            raise ValueError("SmolVLA's adapt_to_pi_aloha remapping is not supported as a frozen base.")
        super().__init__(policy, preprocessor, postprocessor, padding_seed)

    @property
    def num_inference_steps(self) -> int:
        return self.config.num_steps

    @property
    def feature_dim(self) -> int:
        return self.policy.model.vlm_with_expert.config.text_config.hidden_size

    def _encode(self, batch) -> CachedPrefix:
        model = self.policy.model
        images, img_masks = self.policy.prepare_images(batch)
        state = self.policy.prepare_state(batch)
        tokens, masks = batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
        embeddings, pad_masks, att_masks = model.embed_prefix(images, img_masks, tokens, masks, state=state)
        outputs, past_key_values = model.vlm_with_expert.forward(
            attention_mask=make_att_2d_masks(pad_masks, att_masks),
            position_ids=torch.cumsum(pad_masks, dim=1) - 1,
            past_key_values=None,
            inputs_embeds=[embeddings, None],
            use_cache=True,
        )
        return CachedPrefix(past_key_values, pad_masks, features=mean_over_valid_tokens(outputs[0], pad_masks))

    def _velocity(self, prefix: CachedPrefix, x_t: Tensor, t: Tensor) -> Tensor:
        return self.policy.model.denoise_step(prefix.pad_masks, prefix.past_key_values, x_t, t)
