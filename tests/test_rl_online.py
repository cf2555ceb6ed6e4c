"""``lerobot-imagine train``, the online loop, as a user runs it: a real console script in a
subprocess, real sim episodes into the replay buffer, the VTLWM and Imagine-RL trained by
``lerobot-train``, ``lerobot-eval`` at the end; then ``--resume`` after more rounds and
after a kill."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from lerobot.datasets import LeRobotDataset
from tiny_parts import save_tiny_flow_base

from lerobot_imagine.policies.imagine_rl import ImagineRLPolicy

BIN = Path(sys.executable).parent
ENV = dict(os.environ, HF_HUB_OFFLINE="1", MUJOCO_GL="egl")

RL_PRESET = {
    "policy": {"type": "imagine_rl", "device": "cpu", "push_to_hub": False, "image_size": 32, "num_critics": 2,
               "feature_dim": 32, "attention_width": 32, "attention_heads": 2, "attention_head_dim": 16,
               "head_hidden": 32},
    "dataset": {"repo_id": "local/buffer_transitions"},
    "batch_size": 4, "steps": 2, "num_workers": 0, "log_freq": 1, "save_freq": 1000000, "wandb": {"enable": False},
}
WM_PRESET = {
    "policy": {"type": "vtlwm", "device": "cpu", "push_to_hub": False, "image_size": 32, "patch_size": 16,
               "embed_dim": 32, "encoder_depth": 1, "encoder_heads": 2, "predictor_dim": 32, "predictor_depth": 1,
               "predictor_heads": 2, "action_embed_dim": 16, "sigreg_projections": 16},
    "dataset": {"repo_id": "local/buffer_frames"},
    "batch_size": 4, "steps": 2, "num_workers": 0, "log_freq": 1, "save_freq": 1000000, "wandb": {"enable": False},
}


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    work = tmp_path_factory.mktemp("online")
    save_tiny_flow_base(work / "base")
    (work / "rl.json").write_text(json.dumps(RL_PRESET))
    (work / "wm.json").write_text(json.dumps(WM_PRESET))
    return work


def command(parts, out, *extra):
    return [str(BIN / "lerobot-imagine"), "train", "--task=PressButton", f"--base_policy_path={parts / 'base'}",
            f"--output_dir={out}", f"--preset={parts / 'rl.json'}", f"--world_model_preset={parts / 'wm.json'}",
            "--image_size=32", "--episode_length=25", "--batch_size=4", "--eval_batch_size=1", *extra]


def train(parts, out, *extra):
    result = subprocess.run(command(parts, out, *extra), capture_output=True, text=True, timeout=900, env=ENV,
                            cwd=parts)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    return result.stdout + result.stderr


def rounds(out):
    with (out / "rounds.csv").open() as f:
        return list(csv.DictReader(f))


def steps(out):
    state = out / "train" / "checkpoints" / "last" / "training_state" / "training_step.json"
    return json.loads(state.read_text())["step"]


def seeds(out):
    frames = LeRobotDataset("local/buffer_frames", root=out / "buffer" / "frames")
    table = frames.hf_dataset.select_columns(["episode_index", "episode.seed"])
    return sorted({(int(e), int(torch.as_tensor(s).reshape(-1)[0])) for e, s in zip(table["episode_index"], table["episode.seed"], strict=True)})


def test_online_loop_trains_evaluates_and_resumes_with_more_rounds(parts):
    out = parts / "imagine"
    schedule = ["--warmup_episodes=2", "--warmup_steps=2", "--episodes_per_round=1", "--steps_per_round=2"]
    log = train(parts, out, *schedule, "--rounds=1", "--eval_episodes=1")

    # Warm-up with the base alone, one round with the actor, LeRobot's run folder.
    assert "warm-up: success" in log and "round 1/1: success" in log
    assert "PressButton: 1 round(s), 3 episodes, 4 gradient steps" in log
    assert steps(out) == 4
    assert seeds(out) == [(0, 0), (1, 1), (2, 2)]
    assert (out / "world_model" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
    assert (out / "buffer" / "world_model_inputs.safetensors").is_file()
    first = rounds(out)
    assert [r["round"] for r in first] == ["0", "1"] and [r["episodes"] for r in first] == ["2", "1"]
    assert [r["steps"] for r in first] == ["2", "4"]
    assert all(float(r["action_critic_loss"]) >= 0 for r in first)
    assert (out / "rounds.png").stat().st_size > 0 and (out / "rounds.md").is_file()
    results = (out / "results.md").read_text()
    assert "| base |" in results and "| Imagine-RL |" in results and "/ 1 |" in results

    # The checkpoint is an ordinary imagine_rl policy over the frozen base.
    policy = ImagineRLPolicy.from_pretrained(out / "train" / "checkpoints" / "last" / "pretrained_model")
    assert policy.config.use_world_model and Path(policy.config.base_policy_path).is_absolute()

    # Without --resume an existing run is refused; with it, one more round is added.
    refused = subprocess.run(command(parts, out, *schedule, "--rounds=1"), capture_output=True, text=True,
                             timeout=900, env=ENV, cwd=parts)
    assert refused.returncode != 0 and "--resume=true" in refused.stderr
    log = train(parts, out, *schedule, "--rounds=2", "--eval_episodes=0", "--resume=true")
    assert "round 2/2: success" in log and "round 2/2 episodes" in log
    assert "warm-up episodes" not in log and "round 1/2 episodes" not in log  # nothing collected twice
    assert steps(out) == 6 and seeds(out) == [(i, i) for i in range(4)]
    again = rounds(out)
    assert len(again) == 3
    for before, after in zip(first, again, strict=False):
        assert (before["successes"], before["mean_return"], before["steps"]) == (
            after["successes"], after["mean_return"], after["steps"])


def test_dsrl_loop_resumes_after_a_kill_without_losing_or_repeating_episodes(parts):
    out = parts / "dsrl"
    args = ["--use_world_model=false", "--warmup_episodes=4", "--warmup_steps=2", "--rounds=0", "--eval_episodes=0",
            "--episode_length=60"]
    process = subprocess.Popen(command(parts, out, *args), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               env=ENV, cwd=parts)
    info = out / "buffer" / "frames" / "meta" / "info.json"
    deadline = time.time() + 600
    while time.time() < deadline and process.poll() is None:
        if info.is_file() and json.loads(info.read_text())["total_episodes"] >= 1:
            break
        time.sleep(0.2)
    process.send_signal(signal.SIGKILL)
    process.wait()

    log = train(parts, out, *args, "--resume=true")
    assert "PressButton: 0 round(s), 4 episodes, 2 gradient steps" in log
    assert seeds(out) == [(i, i) for i in range(4)]
    assert not (out / "world_model").exists()
    assert not (out / "buffer" / "world_model_inputs.safetensors").exists()
    policy = ImagineRLPolicy.from_pretrained(out / "train" / "checkpoints" / "last" / "pretrained_model")
    assert not policy.config.use_world_model
