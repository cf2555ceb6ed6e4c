"""The paper's world-model analysis on held-out episodes (the command line is
``lerobot-imagine eval-world-model``, :mod:`lerobot_imagine.commands.eval_world_model`).

For every window of every held-out episode (history H, then H_f = 10 imagined steps under
the recorded actions) it compares VTLWM's rollout with the encoded truth: mean cosine
similarity of the visual latents z, and torque MAE / MSE / RMSE (in N·m and N, and in
normalized units τ̂), over all H_f steps and at each step k = 1..H_f.  Three honest
baselines are scored on the same windows: repeating the last observed state, the
training-set mean, and a linear one-step predictor x_{t+1} ≈ W [x_t, a_t, 1] fit by ridge
least squares on the training episodes' consecutive frames (the ridge chosen on held-back
training episodes, :func:`choose_ridge`) and rolled out autoregressively under the same
recorded actions (:func:`fit_linear_predictor`, :func:`linear_rollout`).
The command writes ``world_model_eval.md`` / ``.csv``, ``world_model_horizon.csv``,
``world_model_horizon_<task>.png`` and ``torque_<task>.png`` (measured vs predicted torque
of both arms, from consecutive 10-step rollouts), and the decoded visual predictions of
:mod:`lerobot_imagine.world_model.pixel_decoder`.

    lerobot-imagine eval-world-model --world_model_path=outputs/vtlwm/checkpoints/last/pretrained_model \\
        --heldout=[data/heldout/PressButton] --train=[data/demos/PressButton]
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from lerobot.datasets import LeRobotDataset

from lerobot_imagine.envs import TASKS
from lerobot_imagine.policies.vtlwm import VTLWMPolicy
from lerobot_imagine.policies.vtlwm.latents import encode_dataset

METHODS = ("VTLWM", "repeat last state", "training-set mean", "linear one-step")
#: Ridge strengths (on standardized features) :func:`choose_ridge` tries for the linear
#: one-step predictor, and the one it takes when there is no episode to validate on.
RIDGE_GRID = (1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0)
LINEAR_RIDGE = 1e-3
#: Every how many training episodes one is held out to choose the ridge.
RIDGE_VALIDATION_EVERY = 5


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


def consecutive_pairs(episode_index: torch.Tensor, frame_index: torch.Tensor) -> torch.Tensor:
    """Rows i whose next row i + 1 is the next frame of the same episode."""
    same = (episode_index[1:] == episode_index[:-1]) & (frame_index[1:] == frame_index[:-1] + 1)
    return torch.nonzero(same).flatten()


def fit_linear_predictor(
    x: torch.Tensor, actions: torch.Tensor, episode_index: torch.Tensor, frame_index: torch.Tensor,
    ridge: float = LINEAR_RIDGE,
) -> torch.Tensor:
    """W (D_x, D_x + A + 1) of x_{t+1} ≈ W [x_t, a_t, 1], by ridge least squares on every
    pair of consecutive frames of one episode.

    The fit is of the step x_{t+1} - x_t, so the ridge shrinks W towards repeating the last
    state (not towards the mean, which for slowly changing latents would cost more than the
    step itself).  The features are standardized before the fit, so ``ridge`` (added to the
    diagonal of their covariance; the constant is not penalized) means the same for latents
    and actions of any scale; W is returned in the original units.
    """
    pairs = consecutive_pairs(episode_index, frame_index)
    if len(pairs) == 0:
        raise ValueError("fit_linear_predictor needs at least one pair of consecutive frames of one episode.")
    features = torch.cat([x[pairs], actions[pairs]], dim=1).double()
    targets = (x[pairs + 1] - x[pairs]).double()
    mean, std = features.mean(0), features.std(0, correction=0).clamp_min(1e-8)
    scaled = (features - mean) / std
    target_mean = targets.mean(0)
    gram = scaled.T @ scaled / len(pairs) + ridge * torch.eye(scaled.shape[1], dtype=torch.float64)
    weights = torch.linalg.solve(gram, scaled.T @ (targets - target_mean) / len(pairs))  # (F, D_x)
    w = (weights / std[:, None]).T
    bias = target_mean - w @ mean
    w[:, : x.shape[1]] += torch.eye(x.shape[1], dtype=torch.float64)
    return torch.cat([w, bias[:, None]], dim=1).float()


def choose_ridge(
    x: torch.Tensor, actions: torch.Tensor, episode_index: torch.Tensor, frame_index: torch.Tensor
) -> float:
    """The ridge of :data:`RIDGE_GRID` whose fit on the other training episodes best predicts
    (one step, mean squared error in x) every fifth one, the first included; with a single
    episode, :data:`LINEAR_RIDGE`."""
    episodes = torch.unique(episode_index)
    if len(episodes) < 2:
        return LINEAR_RIDGE
    held = torch.isin(episode_index, episodes[::RIDGE_VALIDATION_EVERY])
    pairs = consecutive_pairs(episode_index[held], frame_index[held])
    xv, av = x[held], actions[held]
    errors = {}
    for ridge in RIDGE_GRID:
        w = fit_linear_predictor(x[~held], actions[~held], episode_index[~held], frame_index[~held], ridge)
        errors[ridge] = ((linear_rollout(w, xv[pairs], av[pairs, None])[:, 0] - xv[pairs + 1]) ** 2).mean().item()
    return min(errors, key=errors.get)


def linear_rollout(w: torch.Tensor, state: torch.Tensor, future_actions: torch.Tensor) -> torch.Tensor:
    """Predicted x_{t+1..t+F} (B, F, D_x) from x_t (B, D_x) under actions a_{t..t+F-1} (B, F, A)."""
    predictions = []
    for step in range(future_actions.shape[1]):
        inputs = torch.cat([state, future_actions[:, step], torch.ones_like(state[:, :1])], dim=1)
        state = inputs @ w.T
        predictions.append(state)
    return torch.stack(predictions, dim=1)


def scores(guess: torch.Tensor, truth: torch.Tensor, d_z: int, std: torch.Tensor) -> dict[str, float]:
    """The metrics of predicted against encoded x (..., D_z + D_τ), averaged over all leading
    dimensions; ``std`` (D_τ) turns τ̂ errors back into N·m and N."""
    cos = torch.nn.functional.cosine_similarity(guess[..., :d_z], truth[..., :d_z], dim=-1)
    err_norm = guess[..., d_z:] - truth[..., d_z:]
    err = err_norm * std
    return {
        "visual_cos": cos.mean().item(),
        "torque_mae": err.abs().mean().item(),
        "torque_mse": (err**2).mean().item(),
        "torque_rmse": (err**2).mean().sqrt().item(),
        "torque_mae_normalized": err_norm.abs().mean().item(),
        "torque_rmse_normalized": (err_norm**2).mean().sqrt().item(),
    }


@dataclass
class Evaluation:
    """What :func:`evaluate` measured on one held-out dataset."""

    #: method → metrics (:func:`scores`) over every window and every step k.
    results: dict[str, dict[str, float]]
    #: method → one metrics dict per step k = 1..H_f, over every window.
    horizon: dict[str, list[dict[str, float]]]
    #: Number of windows scored.
    windows: int
    #: Measured and VTLWM-predicted torque (T, 14) of held-out episode 0, in N·m and N.
    torque_trace: tuple[np.ndarray, np.ndarray]
    #: The ridge strength the linear one-step predictor was fit with.
    linear_ridge: float
    #: Each window's row t in the held-out frames.
    rows: torch.Tensor
    #: VTLWM's predicted x at t + H_f of each window (windows, D_x).
    final_predictions: torch.Tensor
    #: :func:`encode_dataset` of the held-out frames, and of the training frames (the
    #: held-out ones where no training dataset was given), with images when asked.
    heldout_latents: dict[str, torch.Tensor]
    train_latents: dict[str, torch.Tensor]


@torch.no_grad()
def evaluate(
    policy: VTLWMPolicy, heldout: LeRobotDataset, train: LeRobotDataset | None, stride: int, batch_size: int,
    ridge: float | None = None, keep_images: bool = False,
) -> Evaluation:
    """Score VTLWM and the baselines on every window of ``heldout``; the baselines are fit
    on ``train`` (on ``heldout`` itself where it is None), the linear one with ``ridge``
    (None: :func:`choose_ridge`).  ``keep_images`` keeps both datasets' camera frames in
    the returned latents (for the pixel decoder)."""
    cfg = policy.config
    h, f, d_z = cfg.history, cfg.horizon, cfg.embed_dim
    latents = encode_dataset(policy, heldout, batch_size=batch_size, keep_images=keep_images)
    x, actions = latents["x"], columns(heldout, "action")
    rows = windows(latents["episode_index"], latents["frame_index"], h, f, stride)
    past_idx = rows.unsqueeze(1) + torch.arange(-h + 1, 1)
    future_idx = rows.unsqueeze(1) + torch.arange(1, f + 1)
    future_actions = actions[rows.unsqueeze(1) + torch.arange(f)]
    truth = x[future_idx]
    predictions = []
    for chunk in torch.split(torch.arange(len(rows)), batch_size):
        predictions.append(policy.rollout(x[past_idx[chunk]], actions[past_idx[chunk][:, :-1]], future_actions[chunk]))
    if train is not None:
        train_latents = encode_dataset(policy, train, batch_size=batch_size, keep_images=keep_images)
        train_actions = columns(train, "action")
    else:
        train_latents, train_actions = latents, actions
    fit_data = (train_latents["x"], train_actions, train_latents["episode_index"], train_latents["frame_index"])
    ridge = choose_ridge(*fit_data) if ridge is None else ridge
    w = fit_linear_predictor(*fit_data, ridge)
    guesses = {
        "VTLWM": torch.cat(predictions),
        "repeat last state": x[rows].unsqueeze(1).expand_as(truth),
        "training-set mean": train_latents["x"].mean(0).expand_as(truth),
        "linear one-step": linear_rollout(w, x[rows], future_actions),
    }
    std, mean = policy.torque_std, policy.torque_mean
    results = {method: scores(guess, truth, d_z, std) for method, guess in guesses.items()}
    horizon = {method: [scores(guess[:, k], truth[:, k], d_z, std) for k in range(f)]
               for method, guess in guesses.items()}
    episode = latents["episode_index"] == latents["episode_index"][0]
    trace = torque_trace(policy, x[episode], actions[episode], mean, std)
    return Evaluation(results, horizon, len(rows), trace, ridge, rows, guesses["VTLWM"][:, -1], latents,
                      train_latents)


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
