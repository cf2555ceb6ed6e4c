"""LeRobot's view of the sim: env type ``piper`` and the observation keys policies see."""

import numpy as np
import pytest
import torch
from lerobot.envs.factory import make_env, make_env_config
from lerobot.envs.utils import env_to_policy_features, preprocess_observation

from lerobot_imagine.envs import PiperEnvConfig


def test_env_type_builds_a_vector_env_with_lerobot_keys():
    cfg = make_env_config("piper", task="USBPlugIn-v0", cameras=["top", "left_wrist"], observation_height=32,
                          observation_width=48, episode_length=5)
    assert isinstance(cfg, PiperEnvConfig)
    envs = make_env(cfg, n_envs=2)
    vec = envs["piper"][0]
    obs, _ = vec.reset(seed=0)
    batch = preprocess_observation(obs)
    assert set(batch) == {"observation.images.top", "observation.images.left_wrist", "observation.state",
                          "observation.torque"}
    assert batch["observation.images.top"].shape == (2, 3, 32, 48)
    assert batch["observation.torque"].shape == (2, 14) and batch["observation.torque"].dtype == torch.float32
    assert vec.call("_max_episode_steps")[0] == 5
    assert vec.call("task_description")[0].startswith("Hold the USB hub")
    vec.close()


def test_policy_features_match_the_env():
    features = env_to_policy_features(PiperEnvConfig())
    assert features["observation.images.top"].shape == (3, 128, 128)
    assert features["observation.state"].shape == (14,)
    assert features["observation.torque"].shape == (14,)
    assert features["action"].shape == (14,)


def test_default_episode_length_is_the_tasks_own():
    envs = make_env(PiperEnvConfig(task="PegInHole-v0", cameras=[]), n_envs=1)
    vec = envs["piper"][0]
    assert vec.call("_max_episode_steps")[0] == 400
    obs, _ = vec.reset(seed=0)
    assert np.asarray(obs["agent_pos"]).shape == (1, 14)
    vec.close()


def test_unknown_camera_in_config_is_a_clear_error():
    with pytest.raises(ValueError, match=r"Unknown camera\(s\) \['wrist'\] for env type 'piper'"):
        PiperEnvConfig(cameras=["wrist"])
