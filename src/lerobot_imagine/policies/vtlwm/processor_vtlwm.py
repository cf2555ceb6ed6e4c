"""Processors of VTLWM: batching and device placement only (the model normalizes itself)."""

from __future__ import annotations

from lerobot.processor import make_default_pre_post_processors

from .configuration_vtlwm import VTLWMConfig


def make_vtlwm_pre_post_processors(config: VTLWMConfig, dataset_stats=None):
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)
