"""Processors of ``imagine_rl``: batching and device placement only (the frozen base
applies its own processors when it decodes).

A replay-buffer batch carries more than LeRobot's converter keeps (o_{t+1}, the noise, the
query's flags, world-model inputs): the preprocessor passes those through untouched as
complementary data."""

from __future__ import annotations

from typing import Any

from lerobot.processor import make_default_pre_post_processors
from lerobot.processor.converters import batch_to_transition
from lerobot.lerobot_types import TransitionKey
from lerobot.utils.constants import DONE, REWARD, TRUNCATED

from .configuration_imagine_rl import ImagineRLConfig

#: Buffer columns a transition needs besides observation, action and reward.
PASSED_THROUGH = ("next.", "noise", "query.", "wm.")


def batch_to_transition_with_buffer_columns(batch: dict[str, Any]):
    transition = batch_to_transition(batch)
    extra = {k: v for k, v in batch.items()
             if k.startswith(PASSED_THROUGH) and k not in (REWARD, DONE, TRUNCATED)}
    transition[TransitionKey.COMPLEMENTARY_DATA] = {**(transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}), **extra}
    return transition


def make_imagine_rl_pre_post_processors(config: ImagineRLConfig, dataset_stats=None):
    preprocessor, postprocessor = make_default_pre_post_processors(
        config, dataset_stats, normalizer_device=config.device)
    preprocessor.to_transition = batch_to_transition_with_buffer_columns
    return preprocessor, postprocessor
