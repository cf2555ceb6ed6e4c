"""The gym environment: spaces, determinism, rendering and bad input."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from lerobot_imagine.envs import CAMERAS, JOINT_NAMES, TASKS, TORQUE_NAMES, PiperEnv


@pytest.mark.parametrize("task", list(TASKS))
def test_check_env_passes(task):
    env = gym.make(f"piper/{task}-v0", cameras=["top"], observation_height=64, observation_width=64).unwrapped
    check_env(env, skip_render_check=False)
    env.close()


def test_observation_layout_and_units():
    env = PiperEnv("PressButton")
    obs, info = env.reset(seed=0)
    assert set(obs["pixels"]) == set(CAMERAS)
    for image in obs["pixels"].values():
        assert image.shape == (128, 128, 3) and image.dtype == np.uint8
        assert image.std() > 5  # a real picture, not a blank frame
    assert obs["agent_pos"].shape == (14,) and obs["torque"].shape == (14,)
    assert TORQUE_NAMES[0] == "left_joint1.effort" and TORQUE_NAMES[-1] == "right_gripper.effort"
    assert len(JOINT_NAMES) == 14
    assert info == {"is_success": False, "is_severe_failure": False, "failure": "", "action_clipped": False, "task": "PressButton",
                    "progress": {"left_button_mm": 0.0, "left_latched": 0.0, "right_button_mm": 0.0, "right_latched": 0.0}}
    env.close()


def test_effort_contains_the_gravity_holding_torque():
    env = PiperEnv("PressButton", cameras=())
    obs, _ = env.reset(seed=0)
    hold = obs["agent_pos"].copy()
    for _ in range(15):
        obs, *_ = env.step(hold)
    # The arm holds still (servos track the home pose) ...
    assert np.abs(obs["agent_pos"] - hold).max() < 2e-3
    # ... while the shoulder and elbow carry its weight, in N·m, as on the real arm.
    left_shoulder, left_elbow = obs["torque"][1], obs["torque"][2]
    assert abs(left_shoulder) > 1.0 and abs(left_elbow) > 1.0
    assert np.allclose(obs["torque"][1:3], obs["torque"][8:10], atol=0.05)  # both arms alike


def test_same_seed_and_actions_give_identical_observations():
    def rollout():
        env = PiperEnv("PegInHole", observation_height=48, observation_width=48)
        obs, _ = env.reset(seed=7)
        rng = np.random.default_rng(0)
        frames = [obs]
        for _ in range(10):
            action = obs["agent_pos"] + rng.normal(0, 0.05, 14).astype(np.float32)
            obs, *_ = env.step(action)
            frames.append(obs)
        env.close()
        return frames

    a, b = rollout(), rollout()
    for oa, ob in zip(a, b, strict=True):
        np.testing.assert_array_equal(oa["agent_pos"], ob["agent_pos"])
        np.testing.assert_array_equal(oa["torque"], ob["torque"])
        for cam in CAMERAS:
            np.testing.assert_array_equal(oa["pixels"][cam], ob["pixels"][cam])


def test_render_returns_rgb_frame():
    env = PiperEnv("USBPlugIn", cameras=())
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8 and frame.std() > 5
    assert PiperEnv.metadata["render_fps"] == 30
    env.close()


def test_only_observed_cameras_are_rendered():
    env = PiperEnv("PressButton", cameras=["top"])
    obs, _ = env.reset(seed=0)
    assert list(obs["pixels"]) == ["top"]
    assert list(env.observation_space["pixels"].spaces) == ["top"]
    blind = PiperEnv("PressButton", cameras=[])
    obs, _ = blind.reset(seed=0)
    assert "pixels" not in obs and "pixels" not in blind.observation_space.spaces
    blind.step(obs["agent_pos"])
    assert blind._renderers == {}  # no camera observed, nothing rendered
    env.close()


def test_image_size_is_configurable():
    env = PiperEnv("PressButton", cameras=["left_wrist"], observation_height=96, observation_width=64)
    obs, _ = env.reset(seed=0)
    assert obs["pixels"]["left_wrist"].shape == (96, 64, 3)
    env.close()


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.zeros(13, dtype=np.float32), "shape"),
        (np.zeros((2, 14), dtype=np.float32), "shape"),
        (np.array(["a"] * 14), "dtype"),
        (np.full(14, np.nan, dtype=np.float32), "NaN or inf"),
        (np.r_[np.zeros(13), np.inf].astype(np.float32), "right_gripper"),
    ],
)
def test_bad_action_is_refused_and_env_stays_usable(bad, message):
    env = PiperEnv("PressButton", cameras=())
    obs, _ = env.reset(seed=0)
    qpos, time = env.data.qpos.copy(), env.data.time
    with pytest.raises(ValueError, match=message):
        env.step(bad)
    np.testing.assert_array_equal(env.data.qpos, qpos)
    assert env.data.time == time
    obs, reward, terminated, truncated, info = env.step(obs["agent_pos"])
    assert np.all(np.isfinite(obs["torque"])) and not terminated


def test_targets_outside_joint_ranges_are_clipped_and_reported():
    env = PiperEnv("PressButton", cameras=())
    obs, _ = env.reset(seed=0)
    action = obs["agent_pos"].copy()
    action[2] = 5.0  # left joint3 range is [-2.697, 0]
    _, _, _, _, info = env.step(action)
    assert info["action_clipped"] is True
    assert env.data.ctrl[2] == pytest.approx(0.0)
    _, _, _, _, info = env.step(obs["agent_pos"])
    assert info["action_clipped"] is False


def test_integer_actions_are_accepted():
    env = PiperEnv("PressButton", cameras=())
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(14, dtype=np.int64))
    assert info["action_clipped"] is False


def test_unknown_task_and_camera_names_are_clear_errors():
    with pytest.raises(ValueError, match="Unknown PIPER task 'Stacking'.*PegInHole"):
        PiperEnv("Stacking")
    with pytest.raises(ValueError, match=r"Unknown camera\(s\) \['front'\].*left_wrist"):
        PiperEnv("PressButton", cameras=["top", "front"])


def test_timeout_truncates():
    env = gym.make("piper/PressButton-v0", cameras=[], max_episode_steps=3)
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        obs, _, terminated, truncated, info = env.step(obs["agent_pos"])
    assert truncated and not terminated and not info["is_success"]


def test_observations_stay_in_the_declared_space_so_gymnasium_does_not_warn():
    """A closed gripper sits a fraction of a millimetre past its soft joint limit; gymnasium's
    env checker warned that agent_pos left its declared range."""
    env = gym.make("piper/PegInHole-v0", cameras=[])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        obs, _ = env.reset(seed=0)
        expert = env.unwrapped.make_expert(seed=0)
        for _ in range(120):  # through the grasp, where the right gripper closes on the peg
            obs, *_ = env.step(expert())
            assert env.observation_space.contains(obs)
