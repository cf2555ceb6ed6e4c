"""The online loop's collection code, unchanged, on the emulated real robot: a person's
success key ends the episode as a success, the failure key as a plain time-out, and the
effort stop as the severe absorbing failure (−50); ``lerobot-eval`` rolls a policy out
on it (env type ``piper_real``)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from support.piper_emulation import robot_config, when
from support.tiny_parts import save_tiny_flow_base

from lerobot_imagine.envs import PiperEnv
from lerobot_imagine.envs.scene import ARM_SIDES
from lerobot_imagine.piper_real_env import make_robot_env
from lerobot_imagine.rl import QueryRewards, collect_episode


@pytest.fixture(scope="module")
def robot_env():
    env = make_robot_env(robot_config(), image_size=32, outcome_keys="none", episode_length=30)
    yield env
    env.close()


def test_the_robot_env_has_the_simulators_spaces(robot_env):
    sim = PiperEnv(cameras=("left_wrist", "right_wrist", "top"), observation_height=32, observation_width=32)
    real = robot_env.unwrapped
    assert real.action_space.shape == sim.action_space.shape == (14,)
    assert list(real.observation_space.keys()) == list(sim.observation_space.keys())
    for key in ("agent_pos", "torque"):
        assert real.observation_space[key].shape == sim.observation_space[key].shape
    assert {k: s.shape for k, s in real.observation_space["pixels"].items()} == \
           {k: s.shape for k, s in sim.observation_space["pixels"].items()}
    assert real.task_description == sim.task_description


def collect(env, holding_base, seed: int):
    base, noise, _ = holding_base
    return collect_episode(env, base, noise, lambda batch, draws: torch.randn(1, *noise.latent_shape), seed,
                           n_action_steps=10, rewards=QueryRewards())


def test_a_persons_success_key_ends_the_episode_as_a_success(robot_env, holding_base):
    real = robot_env.unwrapped
    when(lambda: real.robot.episode_index == 0 and real.robot._steps >= 12, lambda: real.outcome.press("s"))
    episode = collect(robot_env, holding_base, seed=0)
    assert episode.success and not episode.severe_failure
    assert 12 <= len(episode.frames) < 30
    assert episode.queries[-1]["reward"] == 5.0 and episode.queries[-1]["terminal"]
    assert episode.final_observation["pixels"]["top"].shape == (32, 32, 3)


def test_a_persons_failure_key_ends_the_episode_like_a_time_out(robot_env, holding_base):
    real = robot_env.unwrapped
    when(lambda: real.robot.episode_index == 1 and real.robot._steps >= 5, lambda: real.outcome.press("f"))
    episode = collect(robot_env, holding_base, seed=1)
    assert not episode.success and not episode.severe_failure and len(episode.frames) < 30
    assert episode.queries[-1]["truncated"] and not episode.queries[-1]["terminal"]
    assert episode.queries[-1]["reward"] == QueryRewards().truncation


def test_the_effort_stop_is_the_severe_absorbing_failure(robot_env, holding_base):
    real = robot_env.unwrapped
    shoulder = list(real.robot.observation_features).index("left_joint2.pos")
    limits = real.robot.effort_stop.copy()
    when(lambda: real.robot.episode_index == 2 and real.robot._steps >= 5,
         lambda: real.robot.effort_stop.__setitem__(shoulder, 1.0))
    try:
        episode = collect(robot_env, holding_base, seed=2)
    finally:
        real.robot.effort_stop[:] = limits
    assert episode.severe_failure and not episode.success
    assert episode.queries[-1]["reward"] == -50.0 and episode.queries[-1]["terminal"]
    assert episode.frames[-1]["severe_failure"] and episode.frames[-1]["done"]
    assert all(real.robot.emulator.workcell.arms[side].emergency_stop for side in ARM_SIDES)
    assert np.isfinite(episode.final_observation["torque"]).all()


def test_lerobot_eval_rolls_a_policy_out_on_the_robot(tmp_path):
    policy = save_tiny_flow_base(tmp_path / "policy")
    cfg = robot_config()
    result = subprocess.run(
        [str(Path(sys.executable).parent / "lerobot-eval"), f"--policy.path={policy}", "--policy.device=cpu",
         "--env.type=piper_real", "--env.robot.can_interface=virtual", f"--env.robot.left_can={cfg.left_can}",
         f"--env.robot.right_can={cfg.right_can}", "--env.outcome_keys=none", "--env.observation_height=32",
         "--env.observation_width=32", "--env.episode_length=12", "--eval.n_episodes=1", "--eval.batch_size=1",
         f"--output_dir={tmp_path / 'eval'}"],
        capture_output=True, text=True, timeout=300, env=dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1"),
    )
    assert result.returncode == 0, result.stderr[-3000:]
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1 and info["overall"]["pc_success"] == 0.0
