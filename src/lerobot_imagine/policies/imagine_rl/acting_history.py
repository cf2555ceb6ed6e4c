"""What the frozen VTLWM has seen of the episodes a policy is acting in, so that the
world-model critic can rank candidate chunks at acting time (``action_mode=best_of_k``).

The replay buffer cuts a transition's world-model inputs from per-frame latents
(:func:`~lerobot_imagine.policies.imagine_rl.world_model_inputs.world_model_inputs`).
Acting does the same from the frames of the running episodes: every control step the
VTLWM encodes each environment's observation into x = [z, τ̂] (:meth:`ActingHistory.observe`)
and the executed action is kept (:meth:`ActingHistory.executed`); at a VLA query the
inputs of K candidates per environment are cut from those latents, exactly as for a
buffer row whose query starts at the current frame.

The environments of a batch step together (as LeRobot's evaluation steps its vector env),
so every environment has the same number of frames.
"""

from __future__ import annotations

import torch
from torch import Tensor

from lerobot_imagine.dataset_keys import OBS_TORQUE, WM_EXECUTED_FUTURE, WM_HISTORY, WM_HISTORY_ACTIONS

from .world_model_inputs import world_model_inputs


class ActingHistory:
    """Per-environment latents and executed actions since the last :meth:`reset`."""

    def __init__(self, world_model, horizon: int):
        self.world_model, self.horizon = world_model, horizon
        self.reset()

    def reset(self) -> None:
        #: One (N, D_x) latent per frame and one (N, A) action per executed step.
        self.latents: list[Tensor] = []
        self.actions: list[Tensor] = []

    @property
    def frames(self) -> int:
        return len(self.latents)

    @torch.no_grad()
    def observe(self, batch: dict[str, Tensor]) -> None:
        """Encode the current frame of every environment (the VTLWM's cameras and
        ``observation.torque`` of the batch)."""
        missing = [key for key in (*self.world_model.cameras, OBS_TORQUE) if key not in batch]
        if missing:
            raise KeyError(f"Ranking with the world-model critic needs {missing} in every observation; the batch "
                           f"has {sorted(k for k in batch if k.startswith('observation.'))}.")
        if len(self.latents) != len(self.actions):
            raise RuntimeError(f"ActingHistory: a frame was observed after {len(self.latents)} frames and "
                               f"{len(self.actions)} executed actions; call executed() between frames.")
        images = {camera: batch[camera] for camera in self.world_model.cameras}
        self.latents.append(self.world_model.encode_observations(images, batch[OBS_TORQUE]))

    def executed(self, action: Tensor) -> None:
        """The action (N, A) every environment executed after the latest frame."""
        self.actions.append(action.detach().to(self.latents[-1].device, torch.float32))

    @torch.no_grad()
    def inputs(self, chunks: Tensor) -> dict[str, Tensor]:
        """``wm.*`` (with ``wm.executed_future``) for candidates (N, K, H_a, A) at the latest
        frame, rows ordered environment by environment: (N · K, ...)."""
        n, k = chunks.shape[:2]
        if not self.latents or self.latents[-1].shape[0] != n:
            raise RuntimeError(f"ActingHistory holds {self.frames} frames of "
                               f"{self.latents[-1].shape[0] if self.latents else 0} environments; the candidates "
                               f"are for {n}: observe() the current frame first.")
        frames = self.frames
        latents = torch.stack(self.latents, 1).flatten(0, 1)  # (N · T, D_x), episode by episode
        # The latest frame's own action is the candidate's first, never read: a zero row.
        executed = torch.stack([*self.actions, self.latents[-1].new_zeros(n, chunks.shape[-1])], 1).flatten(0, 1)
        frame_index = torch.arange(frames, device=latents.device).repeat(n)
        rows = torch.arange(n, device=latents.device) * frames + frames - 1
        # The memory is the environment's, the same for its K candidates: cut once, repeated.
        memory = {key: value.repeat_interleave(k, 0) for key, value in
                  world_model_inputs(self.world_model, latents, executed, frame_index, rows, self.horizon).items()}
        candidates = chunks.flatten(0, 1).to(latents.device)[:, : self.horizon]
        memory[WM_EXECUTED_FUTURE] = self.world_model.rollout(memory[WM_HISTORY], memory[WM_HISTORY_ACTIONS],
                                                                candidates)
        return memory
