"""The world-model inputs of a transition, cut from per-frame latents (Φ's data path).

A gradient step never decodes video windows: the frozen VTLWM encodes every frame of the
buffer's frame stream once (``policies.vtlwm.latents.encode_dataset``), and this module turns those latents and the
executed actions into what :class:`~lerobot_imagine.policies.imagine_rl.features.WorldModelHistory`
holds for a query starting at frame t:

- ``history`` / ``history_valid``: x of frames t−H+1 .. t (invalid before the episode start);
- ``history_actions``: the actions executed between those frames (t−H+1 .. t−1);
- ``previous`` / ``previous_valid``: the rollout of H_f steps made from the window ending
  at frame t−H_f under the actions executed since, aligned with frames t−H_f+1 .. t
  (invalid when t−H_f is before the episode start);
- ``executed_future`` (given the executed chunks): the rollout from t under ā_t.

Everything here depends only on frozen parts and recorded data, so it is computed once per
transition when the buffer is prepared.
"""

from __future__ import annotations

import torch
from torch import Tensor

from lerobot_imagine.dataset_keys import (
    WM_EXECUTED_FUTURE,
    WM_HISTORY,
    WM_HISTORY_ACTIONS,
    WM_HISTORY_VALID,
    WM_PREVIOUS,
    WM_PREVIOUS_VALID,
)


def _window(values: Tensor, rows: Tensor, starts: Tensor, length: int) -> tuple[Tensor, Tensor]:
    """values at rows−length+1 .. rows, clamped to each row's episode start, and validity."""
    wanted = rows[:, None] + torch.arange(-length + 1, 1, device=rows.device)
    valid = wanted >= starts[:, None]
    return values[torch.maximum(wanted, starts[:, None])], valid


@torch.no_grad()
def world_model_inputs(world_model, latents: Tensor, actions: Tensor, frame_index: Tensor, rows: Tensor,
                       horizon: int, chunks: Tensor | None = None) -> dict[str, Tensor]:
    """latents (N, D_x) and actions (N, A) of every frame in dataset order, frame_index
    (N,) each frame's index in its episode; rows (B,) the frames where queries start."""
    h = world_model.config.history
    starts = rows - frame_index[rows]
    history, history_valid = _window(latents, rows, starts, h)
    history_actions, _ = _window(actions, rows - 1, starts, h - 1)

    earlier = torch.maximum(rows - horizon, starts)
    earlier_history, _ = _window(latents, earlier, starts, h)
    earlier_actions, _ = _window(actions, earlier - 1, starts, h - 1)
    executed, _ = _window(actions, rows - 1, starts, horizon)  # frames t−H_f .. t−1
    previous = world_model.rollout(earlier_history, earlier_actions, executed)
    previous_valid = (rows - horizon >= starts)[:, None].expand(-1, horizon)
    out = {WM_HISTORY: history, WM_HISTORY_VALID: history_valid, WM_HISTORY_ACTIONS: history_actions,
           WM_PREVIOUS: previous, WM_PREVIOUS_VALID: previous_valid.clone()}
    if chunks is not None:
        out[WM_EXECUTED_FUTURE] = world_model.rollout(history, history_actions, chunks[:, :horizon])
    return out
