"""Per-frame latents of a whole dataset, encoded once by a frozen VTLWM.

The RL side never decodes video windows in a gradient step: ``lerobot-imagine
prepare-buffer`` encodes x_t = [z_t, τ̂_t] of every frame of the replay buffer once with
:func:`encode_dataset`, and the world-model inputs of every transition are cut from those
latents (``policies.imagine_rl.world_model_inputs``); ``eval-world-model`` encodes its
held-out episodes the same way.
"""

from __future__ import annotations

import torch
from torch import Tensor
from tqdm import tqdm

from lerobot_imagine.dataset_keys import OBS_TORQUE

from .modeling_vtlwm import VTLWMPolicy


@torch.no_grad()
def encode_dataset(
    policy: VTLWMPolicy, dataset, batch_size: int = 64, num_workers: int = 0, keep_images: bool = False
) -> dict[str, Tensor]:
    """x for every frame of a LeRobotDataset loaded without delta timestamps.

    Returns ``"x"`` (N, D_z + D_τ) and the frames' ``"index"``, ``"episode_index"`` and
    ``"frame_index"``; with ``keep_images``, also ``"images"``: the frames of the policy's
    cameras as uint8 (N, cameras, 3, h, w), in ``policy.cameras`` order (the cameras must
    share one resolution), decoded in the same pass.
    """
    policy.eval()
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers)
    out = {"x": [], "index": [], "episode_index": [], "frame_index": []} | ({"images": []} if keep_images else {})
    device = next(policy.parameters()).device
    for batch in tqdm(loader, desc="encoding frames", leave=False):
        images = {cam: batch[cam].to(device) for cam in policy.cameras}
        out["x"].append(policy.encode_observations(images, batch[OBS_TORQUE].to(device)).cpu())
        for key in ("index", "episode_index", "frame_index"):
            out[key].append(batch[key].long())
        if keep_images:
            shapes = {cam: tuple(batch[cam].shape[1:]) for cam in policy.cameras}
            if len(set(shapes.values())) > 1:
                raise ValueError(f"keep_images needs cameras of one resolution; the dataset's are {shapes}.")
            frames = torch.stack([batch[cam] for cam in policy.cameras], dim=1)
            out["images"].append((frames * 255).round().clamp(0, 255).to(torch.uint8))
    return {key: torch.cat(values) for key, values in out.items()}
