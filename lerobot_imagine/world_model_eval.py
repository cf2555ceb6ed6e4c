"""The paper's world-model analysis on held-out episodes (the command line is
``lerobot-imagine eval-world-model``, :mod:`lerobot_imagine.commands.eval_world_model`).

For every window of every held-out episode (history H, then H_f = 10 imagined steps under
the recorded actions) it compares VTLWM's rollout with the encoded truth: mean cosine
similarity of the visual latents z, and torque MAE / MSE / RMSE (in N·m and N, and in
normalized units τ̂).  Two honest baselines are scored on the same windows: repeating
the last observed state, and the training-set mean.  Writes ``world_model_eval.md`` and
``.csv`` and ``torque_<task>.png`` (measured vs predicted torque of both arms, from
consecutive 10-step rollouts).

    lerobot-imagine eval-world-model --world_model_path=outputs/vtlwm/checkpoints/last/pretrained_model \\
        --heldout=[data/heldout/PressButton] --train=[data/demos/PressButton]
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from lerobot.datasets import LeRobotDataset

from lerobot_imagine.envs import TASKS
from lerobot_imagine.policies.vtlwm import VTLWMPolicy
from lerobot_imagine.policies.vtlwm.latents import encode_dataset

METHODS = ("VTLWM", "repeat last state", "training-set mean")


def load_dataset(root: str) -> LeRobotDataset:
    return LeRobotDataset(f"local/{Path(root).name}", root=root, video_backend="pyav")


def task_name(dataset: LeRobotDataset) -> str:
    description = dataset.meta.tasks.index[0]
    return next((name for name, task in TASKS.items() if task.description == description), Path(dataset.root).name)


def columns(dataset: LeRobotDataset, key: str) -> torch.Tensor:
    return torch.as_tensor(np.stack(dataset.hf_dataset.with_format("numpy")[key]), dtype=torch.float32)


def windows(episode_index: torch.Tensor, frame_index: torch.Tensor, history: int, horizon: int, stride: int):
    """Rows t whose episode has H frames up to t and H_f frames after it."""
    rows = []
    for ep in torch.unique(episode_index):
        idx = torch.nonzero(episode_index == ep).flatten()
        length = len(idx)
        rows.extend(idx[t].item() for t in range(history - 1, length - horizon, stride))
    return torch.tensor(rows, dtype=torch.long)


@torch.no_grad()
def evaluate(policy: VTLWMPolicy, heldout: LeRobotDataset, train: LeRobotDataset | None, stride: int, batch_size: int):
    cfg = policy.config
    h, f, d_z = cfg.history, cfg.horizon, cfg.embed_dim
    latents = encode_dataset(policy, heldout, batch_size=batch_size)
    x, actions = latents["x"], columns(heldout, "action")
    rows = windows(latents["episode_index"], latents["frame_index"], h, f, stride)
    past_idx = rows.unsqueeze(1) + torch.arange(-h + 1, 1)
    future_idx = rows.unsqueeze(1) + torch.arange(1, f + 1)
    truth = x[future_idx]
    predictions = []
    for chunk in torch.split(torch.arange(len(rows)), batch_size):
        predictions.append(policy.rollout(
            x[past_idx[chunk]], actions[past_idx[chunk][:, :-1]], actions[rows[chunk].unsqueeze(1) + torch.arange(f)]
        ))
    train_x = encode_dataset(policy, train, batch_size=batch_size)["x"] if train is not None else x
    guesses = {
        "VTLWM": torch.cat(predictions),
        "repeat last state": x[rows].unsqueeze(1).expand_as(truth),
        "training-set mean": train_x.mean(0).expand_as(truth),
    }
    std, mean = policy.torque_std, policy.torque_mean
    results = {}
    for method, guess in guesses.items():
        cos = torch.nn.functional.cosine_similarity(guess[..., :d_z], truth[..., :d_z], dim=-1)
        err_norm = guess[..., d_z:] - truth[..., d_z:]
        err = err_norm * std
        results[method] = {
            "visual_cos": cos.mean().item(),
            "torque_mae": err.abs().mean().item(),
            "torque_mse": (err**2).mean().item(),
            "torque_rmse": (err**2).mean().sqrt().item(),
            "torque_mae_normalized": err_norm.abs().mean().item(),
            "torque_rmse_normalized": (err_norm**2).mean().sqrt().item(),
        }
    episode = latents["episode_index"] == latents["episode_index"][0]
    trace = torque_trace(policy, x[episode], actions[episode], mean, std)
    return results, len(rows), trace


@torch.no_grad()
def torque_trace(policy: VTLWMPolicy, x: torch.Tensor, actions: torch.Tensor, mean, std):
    """Measured torque of one episode and consecutive H_f-step rollouts covering it."""
    h, f, d_z = policy.config.history, policy.config.horizon, policy.config.embed_dim
    measured = x[:, d_z:] * std + mean
    predicted = torch.full_like(measured, float("nan"))
    for t in range(h - 1, len(x) - f, f):
        rollout = policy.rollout(x[None, t - h + 1 : t + 1], actions[None, t - h + 1 : t], actions[None, t : t + f])
        predicted[t + 1 : t + 1 + f] = rollout[0, :, d_z:] * std + mean
    return measured.numpy(), predicted.numpy()
