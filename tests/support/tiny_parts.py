"""Small, random-weight parts of the pipeline shared by the tests: policy features for the
sim's three cameras, and a flow_base folder that loads as a frozen base."""

from pathlib import Path

import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.processor import make_default_pre_post_processors

from lerobot_imagine.envs.piper_env import HOME_ARM, HOME_GRIPPER
from lerobot_imagine.policies.flow_base import FlowBaseConfig, FlowBasePolicy

CAMERAS = ("left_wrist", "right_wrist", "top")


def features(config, size: int = 32, torque: bool = False):
    """Give ``config`` the sim's inputs (three size² cameras, 14 joint positions, optionally
    the torque) and its 14 joint targets."""
    config.input_features = {f"observation.images.{c}": PolicyFeature(FeatureType.VISUAL, (3, size, size))
                             for c in CAMERAS}
    config.input_features["observation.state"] = PolicyFeature(FeatureType.STATE, (14,))
    if torque:
        config.input_features["observation.torque"] = PolicyFeature(FeatureType.STATE, (14,))
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (14,))}
    return config


def save_tiny_flow_base(folder: Path, size: int = 32, seed: int = 0, action_std: float = 1e-3) -> Path:
    """A random flow_base whose chunks stay within a few ``action_std`` of the home pose (a few
    mrad by default), saved with its processors: ``load_frozen_base(folder)`` takes it."""
    torch.manual_seed(seed)
    config = features(FlowBaseConfig(device="cpu", push_to_hub=False, image_size=size), size)
    home = torch.tensor([*HOME_ARM, HOME_GRIPPER] * 2)
    stats = {"action": {"mean": home, "std": torch.full((14,), action_std)},
             "observation.state": {"mean": home, "std": torch.ones(14)}}
    policy, (pre, post) = FlowBasePolicy(config), make_default_pre_post_processors(config, stats)
    for part in (policy, pre, post):
        part.save_pretrained(folder)
    return folder
