"""Processors of ``flow_base``: LeRobot's defaults (state and action normalized by their
dataset mean and std, images passed as they are)."""

from __future__ import annotations

from lerobot.processor import make_default_pre_post_processors

from .configuration_flow_base import FlowBaseConfig


def make_flow_base_pre_post_processors(config: FlowBaseConfig, dataset_stats=None):
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)
