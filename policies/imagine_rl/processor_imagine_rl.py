"""Processors of ``imagine_rl``: batching and device placement only (the frozen base
applies its own processors when it decodes)."""

from __future__ import annotations

from lerobot.processor import make_default_pre_post_processors

from .configuration_imagine_rl import ImagineRLConfig


def make_imagine_rl_pre_post_processors(config: ImagineRLConfig, dataset_stats=None):
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)
