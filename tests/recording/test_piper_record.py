"""Sim and real share one data format: ``piper`` and ``piper_sim`` have the same features;
``lerobot-imagine record --robot.type=piper --teleop.type=piper_leader`` writes a valid
dataset through the emulator (real piper_sdk, virtual CAN bus, MuJoCo behind it) whose
feature spec equals a ``piper_sim`` recording's; a VTLWM trained in sim runs on it;
the operator's success key ends a recorded episode."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.datasets import LeRobotDataset
from lerobot.policies.factory import make_policy
from support.piper_emulation import IMAGE_SIZE, leader_config, robot_config, when

from lerobot_imagine.envs import JOINT_NAMES, make_task
from lerobot_imagine.policies.vtlwm import VTLWMConfig, VTLWMPolicy
from lerobot_imagine.recording.features import episode_outcomes, piper_dataset_features
from lerobot_imagine.recording.record import PiperDatasetConfig, PiperRecordConfig, record
from lerobot_imagine.robots import Piper, PiperSim, PiperSimConfig
from lerobot_imagine.teleoperators import PiperLeader
from lerobot_imagine.world_model.evaluation import evaluate

BIN = Path(sys.executable).parent
FRAMES_PER_EPISODE = 15  # --dataset.episode_time_s=0.5 at 30 Hz
H = 6


def test_piper_and_piper_sim_have_the_same_features_in_the_same_order():
    real = Piper(robot_config())
    sim = PiperSim(PiperSimConfig(image_height=IMAGE_SIZE, image_width=IMAGE_SIZE))
    assert list(real.observation_features.items()) == list(sim.observation_features.items())
    assert list(real.action_features.items()) == list(sim.action_features.items())
    for videos in (True, False):
        assert piper_dataset_features(real, videos) == piper_dataset_features(sim, videos)


@pytest.fixture(scope="module")
def real_dataset(tmp_path_factory) -> Path:
    cfg = robot_config()
    root = tmp_path_factory.mktemp("piper_real") / "data"
    result = subprocess.run(
        [str(BIN / "lerobot-imagine"), "record", "--robot.type=piper", "--robot.can_interface=virtual",
         f"--robot.id={cfg.id}", f"--robot.left_can={cfg.left_can}", f"--robot.right_can={cfg.right_can}",
         f"--robot.image_height={IMAGE_SIZE}", f"--robot.image_width={IMAGE_SIZE}",
         "--teleop.type=piper_leader", "--teleop.can_interface=virtual", "--teleop.outcome_keys=none",
         "--teleop.emulated_motion=expert", f"--teleop.robot_id={cfg.id}",
         "--dataset.repo_id=local/piper_real", f"--dataset.root={root}", "--dataset.num_episodes=2",
         "--dataset.episode_time_s=0.5"],
        capture_output=True, text=True, timeout=300, env=dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1"),
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    assert "saved 2 episode(s)" in result.stdout
    return root


@pytest.fixture(scope="module")
def sim_dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("piper_sim") / "data"
    record(PiperRecordConfig(
        robot=PiperSimConfig(image_height=IMAGE_SIZE, image_width=IMAGE_SIZE),
        dataset=PiperDatasetConfig(repo_id="local/piper_sim", root=str(root), num_episodes=2, episode_time_s=0.5),
    ))
    return root


def test_recording_through_the_emulator_writes_a_valid_dataset(real_dataset):
    dataset = LeRobotDataset("local/piper_real", root=real_dataset, video_backend="pyav")
    assert dataset.meta.robot_type == "piper"
    assert dataset.num_episodes == 2 and dataset.num_frames == 2 * FRAMES_PER_EPISODE
    assert [row["seed"] for row in episode_outcomes(dataset)] == [0, 1]
    assert [row["operator"] for row in episode_outcomes(dataset)] == [None, None]  # a person's, not a profile's
    frame = dataset[3]
    assert frame["observation.state"].shape == (14,) and frame["observation.torque"].shape == (14,)
    assert frame["observation.images.top"].shape == (3, IMAGE_SIZE, IMAGE_SIZE)
    assert frame["task"] == make_task("PressButton").description
    # Efforts in N·m: the shoulders hold the arms up.
    shoulder = JOINT_NAMES.index("left_joint2")
    assert 1.0 < abs(float(frame["observation.torque"][shoulder])) < 8.0
    # The emulated operator (the task's scripted expert on the leaders) moved the arms.
    actions = np.stack([dataset[i]["action"].numpy() for i in range(FRAMES_PER_EPISODE)])
    states = np.stack([dataset[i]["observation.state"].numpy() for i in range(FRAMES_PER_EPISODE)])
    assert np.ptp(actions, axis=0).max() > 0.01 and np.ptp(states, axis=0).max() > 0.01


def test_sim_and_emulated_real_datasets_have_identical_feature_specs(real_dataset, sim_dataset):
    real = LeRobotDataset("local/piper_real", root=real_dataset).meta
    sim = LeRobotDataset("local/piper_sim", root=sim_dataset).meta
    assert real.features == sim.features
    assert real.fps == sim.fps == 30


def tiny_vtlwm(meta) -> VTLWMPolicy:
    cfg = VTLWMConfig(history=H, horizon=4, image_size=IMAGE_SIZE, patch_size=8, embed_dim=32, encoder_depth=1,
                      encoder_heads=2, predictor_dim=32, predictor_depth=1, predictor_heads=2, action_embed_dim=16,
                      sigreg_projections=32, device="cpu", push_to_hub=False)
    torch.manual_seed(0)
    return make_policy(cfg, ds_meta=meta)


def train_a_little(policy: VTLWMPolicy, root: Path, repo_id: str) -> None:
    meta = LeRobotDataset(repo_id, root=root).meta
    delta = {key: [i / 30 for i in range(H + 1)] for key in meta.features if key.startswith("observation.")}
    delta["action"] = [i / 30 for i in range(H)]
    dataset = LeRobotDataset(repo_id, root=root, delta_timestamps=delta, video_backend="pyav")
    batch = next(iter(torch.utils.data.DataLoader(dataset, batch_size=8, shuffle=True,
                                                  generator=torch.Generator().manual_seed(0))))
    optimizer = torch.optim.AdamW(policy.parameters(), lr=2e-3)
    policy.train()
    for _ in range(3):
        loss, _ = policy(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()


def test_a_vtlwm_trained_in_sim_loads_and_runs_on_the_real_robots_data(real_dataset, sim_dataset, tmp_path):
    policy = tiny_vtlwm(LeRobotDataset("local/piper_sim", root=sim_dataset).meta)
    train_a_little(policy, sim_dataset, "local/piper_sim")
    policy.save_pretrained(tmp_path / "vtlwm")
    loaded = VTLWMPolicy.from_pretrained(tmp_path / "vtlwm").eval()
    other = LeRobotDataset("local/piper_real", root=real_dataset, video_backend="pyav")
    evaluation = evaluate(loaded, other, other, stride=2, batch_size=16)
    measured, predicted = evaluation.torque_trace
    assert evaluation.windows > 0 and measured.shape == predicted.shape and measured.shape[1] == 14
    assert all(np.isfinite(value) for row in evaluation.results.values() for value in row.values())


def test_the_operators_success_key_ends_a_recorded_episode_as_a_success(tmp_path):
    cfg = robot_config(rest_on_disconnect=False)
    record_cfg = PiperRecordConfig(robot=cfg, teleop=leader_config(cfg), dataset=PiperDatasetConfig(
        repo_id="local/piper_marked", root=str(tmp_path / "data"), num_episodes=1, episode_time_s=2.0, video=False))
    robot, teleop = Piper(cfg), PiperLeader(record_cfg.teleop)
    when(lambda: robot.is_connected and robot._steps >= 4, lambda: teleop.human_outcome.press("s"))
    dataset = record(record_cfg, robot=robot, teleop=teleop)
    assert 4 <= dataset.num_frames < 60
    assert episode_outcomes(dataset)[0]["success"] and not episode_outcomes(dataset)[0]["severe_failure"]
    last = dataset[dataset.num_frames - 1]
    assert bool(last["next.success"]) and bool(last["next.done"])
