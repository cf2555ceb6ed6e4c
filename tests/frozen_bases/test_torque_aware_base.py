"""The TA-VLA-style torque-aware flow_base: its torque history as one token of the action
expert and its auxiliary torque prediction, trained with lerobot-train on a recorded
episode and run in lerobot-eval; the history it keeps while acting; and the frozen-base
loader's refusal."""

import json
import math
import re

import pytest
import torch
from lerobot.policies.factory import make_pre_post_processors
from support.console import BIN, run
from support.tiny_parts import CAMERAS, features

from lerobot_imagine.configs import find_preset
from lerobot_imagine.frozen_bases import load_frozen_base
from lerobot_imagine.policies.flow_base import FlowBaseConfig, FlowBasePolicy

PRESET = find_preset("configs/flow_base/cpu_torque_aware.json")
SIZE = 32


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One recorded PressButton episode and 4 lerobot-train steps of the preset on it."""
    work = tmp_path_factory.mktemp("torque_aware")
    record = run([BIN / "lerobot-imagine", "record", "--robot.task=PressButton", f"--robot.image_height={SIZE}",
                  f"--robot.image_width={SIZE}", "--dataset.video=false", "--dataset.repo_id=local/piper",
                  f"--dataset.root={work / 'demos'}", "--dataset.num_episodes=1"], cwd=work)
    assert record.returncode == 0, record.stderr[-3000:]
    train = run([BIN / "lerobot-train", f"--config_path={PRESET}", f"--policy.image_size={SIZE}",
                 "--dataset.repo_id=local/piper", f"--dataset.root={work / 'demos'}", "--steps=4", "--batch_size=8",
                 "--num_workers=0", "--save_freq=4", "--log_freq=2", f"--output_dir={work / 'train'}"], cwd=work)
    assert train.returncode == 0, train.stdout[-3000:] + train.stderr[-3000:]
    return work, train.stdout + train.stderr


def tiny_policy(seed=0, **torque) -> FlowBasePolicy:
    torch.manual_seed(seed)
    config = FlowBaseConfig(device="cpu", push_to_hub=False, image_size=SIZE, **torque)
    return FlowBasePolicy(features(config, SIZE, torque=True)).eval()


def frame(torque: torch.Tensor, batch: int = 2, seed: int = 0) -> dict:
    """An acting batch (one frame per row): fixed images and state, the given torque."""
    g = torch.Generator().manual_seed(seed)
    obs = {f"observation.images.{c}": torch.rand(batch, 3, SIZE, SIZE, generator=g) for c in CAMERAS}
    return obs | {"observation.state": torch.randn(batch, 14, generator=g), "observation.torque": torque}


def windowed(obs: dict, torques: torch.Tensor, deltas: list[int]) -> dict:
    """The training layout of ``obs``: every observation key along a time axis of
    len(deltas) frames (the images and state repeated), the torque frames ``torques``."""
    now = {k: v[:, None].expand(-1, len(deltas), *v.shape[1:]) for k, v in obs.items()}
    return now | {"observation.torque": torques}


def test_preset_trains_with_lerobot_train_and_logs_a_finite_torque_loss(trained):
    work, log = trained
    losses = [float(v) for v in re.findall(r"torque_mse:([-+0-9.e]+|nan|inf)", log)]
    assert len(losses) == 2 and all(math.isfinite(v) for v in losses), log[-2000:]
    checkpoint = work / "train" / "checkpoints" / "last" / "pretrained_model"
    saved = json.loads((checkpoint / "config.json").read_text())
    assert (saved["torque_history"], saved["torque_stride"], saved["torque_prediction_weight"]) == (4, 5, 0.1)
    assert saved["input_features"]["observation.torque"]["shape"] == [14]
    policy = FlowBasePolicy.from_pretrained(checkpoint)
    assert policy.config.observation_delta_indices == [-15, -10, -5, 0, 10]
    assert policy.torque_encoder[0].in_features == 4 * 14 and policy.torque_out.out_features == 14
    # The preprocessor normalizes the torque by the dataset's mean and std, as the state.
    preprocessor, _ = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    stats = json.loads((work / "demos" / "meta" / "stats.json").read_text())["observation.torque"]
    raw = torch.randn(1, 14) * 3
    normalized = preprocessor(frame(raw, batch=1))["observation.torque"]
    torch.testing.assert_close(normalized, (raw - torch.tensor(stats["mean"])) / torch.tensor(stats["std"]),
                               atol=1e-4, rtol=1e-4)


def test_torque_aware_base_runs_in_lerobot_eval(trained):
    work, _ = trained
    out = work / "eval"
    result = run([BIN / "lerobot-eval", "--env.type=piper", "--env.task=PressButton-v0",
                  f"--env.observation_height={SIZE}", f"--env.observation_width={SIZE}", "--env.episode_length=15",
                  f"--policy.path={work / 'train/checkpoints/last/pretrained_model'}", "--policy.device=cpu",
                  "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={out}"], cwd=work)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert len(json.loads((out / "eval_info.json").read_text())["per_task"][0]["metrics"]["successes"]) == 1


def test_the_torque_history_changes_the_chunk_and_the_plain_base_ignores_torque():
    policy = tiny_policy(torque_history=4, torque_stride=5, torque_prediction_weight=0.1)
    deltas = policy.config.observation_delta_indices
    obs, noise = frame(torch.zeros(2, 14)), torch.randn(2, 30, 14)
    torques = torch.randn(2, len(deltas), 14)
    chunk = policy.predict_action_chunk(windowed(obs, torques, deltas), noise=noise)
    assert torch.equal(chunk, policy.predict_action_chunk(windowed(obs, torques.clone(), deltas), noise=noise))
    earlier = torques.clone()
    earlier[:, 0] += 1.0  # only τ_(t-15) differs: the current frame and the future target stay
    changed = policy.predict_action_chunk(windowed(obs, earlier, deltas), noise=noise)
    assert not torch.allclose(chunk, changed, atol=1e-4)
    future = torques.clone()
    future[:, -1] += 1.0  # the auxiliary target τ_(t+H_q) is no input
    assert torch.equal(chunk, policy.predict_action_chunk(windowed(obs, future, deltas), noise=noise))

    plain = tiny_policy()
    assert plain.config.observation_delta_indices is None
    assert not any(name.startswith("torque") for name in plain.state_dict())
    first = plain.predict_action_chunk(frame(torch.zeros(2, 14)), noise=noise)
    assert torch.equal(first, plain.predict_action_chunk(frame(torch.randn(2, 14) * 5), noise=noise))


def test_select_action_keeps_the_history_across_calls_and_reset_clears_it():
    policy = tiny_policy(torque_history=4, torque_stride=5)
    g = torch.Generator().manual_seed(1)
    first = torch.randn(20, 2, 14, generator=g)
    second = first.clone()
    second[1:10] = torch.randn(9, 2, 14, generator=g)  # same τ_0 and τ_10 .. τ_19, other frames between

    def episode(torques):
        policy.reset()
        torch.manual_seed(7)  # the same noise draws in every episode
        return torch.stack([policy.select_action(frame(tau)) for tau in torques])

    a, b, again = episode(first), episode(second), episode(first)
    assert torch.equal(a, again)  # reset() forgot the other episode's frames
    assert torch.equal(a[:10], b[:10])  # the first chunk saw τ_0 only (padded as LeRobot pads)
    assert not torch.allclose(a[10:], b[10:], atol=1e-4)  # the second saw τ_0 and τ_5 too

    # What select_action kept is what LeRobot's delta frames give in training: at frame 12,
    # frames 12 − 15, 12 − 10, 12 − 5, 12 clamped to the episode's start.
    policy.reset()
    for tau in first[:12]:
        policy.select_action(frame(tau))
    noise = torch.randn(2, 30, 14)
    acting = policy.predict_action_chunk(frame(first[12]), noise=noise)
    history = torch.stack([first[max(12 + d, 0)] for d in policy.config.observation_delta_indices], dim=1)
    training = windowed(frame(first[12]), history, policy.config.observation_delta_indices)
    torch.testing.assert_close(acting, policy.predict_action_chunk(training, noise=noise))
    with pytest.raises(ValueError, match="Call reset"):
        policy.predict_action_chunk(frame(torch.zeros(3, 14), batch=3), noise=torch.randn(3, 30, 14))


def test_frozen_base_loader_refuses_the_torque_aware_base(trained):
    work, _ = trained
    with pytest.raises(ValueError, match=r"torque_history=4 .*Supported: flow_base with torque_history=0"):
        load_frozen_base(work / "train", device="cpu")
