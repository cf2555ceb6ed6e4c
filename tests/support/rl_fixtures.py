"""Module fixtures the RL tests of several folders share: a frozen base that holds the home
pose in the real simulator, and a small replay buffer prepared for training."""

import gymnasium as gym
import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.processor import make_default_pre_post_processors

import lerobot_imagine.envs  # noqa: F401  (registers piper/*)
from lerobot_imagine.envs.piper_env import HOME_ARM, HOME_GRIPPER
from lerobot_imagine.frozen_bases import (
    FlowBaseNoisePolicy,
    load_frozen_base,
    make_noise_parameterization,
)
from lerobot_imagine.policies.flow_base import FlowBaseConfig, FlowBasePolicy
from lerobot_imagine.policies.vtlwm import VTLWMConfig, VTLWMPolicy
from lerobot_imagine.rl import collect_episode
from lerobot_imagine.rl.buffer import ReplayBuffer
from support.console import BIN, run
from support.tiny_parts import CAMERAS, features, save_tiny_flow_base


@pytest.fixture(scope="module")
def holding_base():
    """A flow_base with random weights whose action statistics hold the home pose."""
    torch.manual_seed(0)
    cams = [f"observation.images.{c}" for c in ("left_wrist", "right_wrist", "top")]
    config = FlowBaseConfig(device="cpu", push_to_hub=False, image_size=32)
    config.input_features = {c: PolicyFeature(FeatureType.VISUAL, (3, 32, 32)) for c in cams}
    config.input_features["observation.state"] = PolicyFeature(FeatureType.STATE, (14,))
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (14,))}
    # Action statistics centred on the home pose with a tiny spread: the untrained base holds still.
    home = torch.tensor([*HOME_ARM, HOME_GRIPPER] * 2)
    stats = {"action": {"mean": home, "std": torch.full((14,), 1e-3)},
             "observation.state": {"mean": home, "std": torch.ones(14)}}
    base = FlowBaseNoisePolicy(FlowBasePolicy(config), *make_default_pre_post_processors(config, stats))
    noise = make_noise_parameterization("knots", 30, 14, knots=4)
    env = gym.make("piper/PressButton-v0", observation_height=32, observation_width=32, max_episode_steps=25)
    return base, noise, env


@pytest.fixture(scope="module")
def buffer(tmp_path_factory):
    work = tmp_path_factory.mktemp("rl")
    save_tiny_flow_base(work / "base")
    wm_config = features(VTLWMConfig(device="cpu", push_to_hub=False, image_size=32, patch_size=16, embed_dim=32,
                                     encoder_depth=1, encoder_heads=2, predictor_dim=32, predictor_depth=1,
                                     predictor_heads=2, action_embed_dim=16), torque=True)
    VTLWMPolicy(wm_config).save_pretrained(work / "wm")

    base = load_frozen_base(work / "base", device="cpu")
    noise = make_noise_parameterization("full_chunk", 30, 14)
    env = gym.make("piper/PressButton-v0", observation_height=32, observation_width=32, max_episode_steps=25)
    replay = ReplayBuffer.open(work / "buffer", list(CAMERAS), (32, 32, 3), noise.latent_shape, (30, 14))
    for seed in range(3):
        episode = collect_episode(env, base, noise, lambda b, draws: torch.randn(1, *noise.latent_shape), seed=seed)
        replay.add(episode, seed, env.unwrapped.task_description)
    replay.close()
    prepared = run([str(BIN / "lerobot-imagine"), "prepare-buffer", f"--buffer={work / 'buffer'}",
                    f"--world_model_path={work / 'wm'}"], cwd=work)
    assert prepared.returncode == 0, prepared.stdout[-3000:] + prepared.stderr[-3000:]
    return work
