"""Processors of ``imagine_rl``: batching and device placement only (the frozen base
applies its own processors when it decodes).

A replay-buffer batch passes LeRobot's batch converter whole: o_{t+1} is stored under
``observation.next.*``, the query's end under ``next.reward`` / ``next.done`` /
``next.truncated``, and the world-model inputs are looked up by the transition's ``index``,
so a processor reloaded from a checkpoint (``--resume``, ``--policy.path``) keeps what the
update reads, like a fresh one."""

from __future__ import annotations

from lerobot.processor import make_default_pre_post_processors

from .configuration_imagine_rl import ImagineRLConfig


def make_imagine_rl_pre_post_processors(config: ImagineRLConfig, dataset_stats=None):
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)
