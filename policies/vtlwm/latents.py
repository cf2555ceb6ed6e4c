"""Per-frame latents of a whole dataset, encoded once by a frozen VTLWM.

The RL side never decodes video windows in a gradient step: it reads x_t = [z_t, τ̂_t]
for every frame from a file written once here (``lerobot-imagine encode-latents``), and
cuts the H-frame histories it needs with :meth:`FrozenLatents.history`.

File (safetensors): ``x`` (N, D_x) float32, ``index`` / ``episode_index`` /
``frame_index`` (N,) int64, in dataset order; metadata: the world model and dataset it
came from and D_z.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torch import Tensor
from tqdm import tqdm

from .configuration_vtlwm import TORQUE_KEY
from .modeling_vtlwm import VTLWMPolicy


@torch.no_grad()
def encode_dataset(policy: VTLWMPolicy, dataset, batch_size: int = 64, num_workers: int = 0) -> dict[str, Tensor]:
    """x for every frame of a LeRobotDataset loaded without delta timestamps."""
    policy.eval()
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers)
    out = {"x": [], "index": [], "episode_index": [], "frame_index": []}
    device = next(policy.parameters()).device
    for batch in tqdm(loader, desc="encoding frames", leave=False):
        images = {cam: batch[cam].to(device) for cam in policy.cameras}
        out["x"].append(policy.encode_observations(images, batch[TORQUE_KEY].to(device)).cpu())
        for key in ("index", "episode_index", "frame_index"):
            out[key].append(batch[key].long())
    return {key: torch.cat(values) for key, values in out.items()}


@dataclass
class FrozenLatents:
    x: Tensor
    index: Tensor
    episode_index: Tensor
    frame_index: Tensor
    embed_dim: int

    def save(self, path: str | Path, **metadata: str) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        tensors = {"x": self.x, "index": self.index, "episode_index": self.episode_index, "frame_index": self.frame_index}
        save_file({k: v.contiguous() for k, v in tensors.items()}, str(path),
                  metadata={"embed_dim": str(self.embed_dim), **metadata})

    @classmethod
    def load(cls, path: str | Path) -> FrozenLatents:
        from safetensors import safe_open

        with safe_open(str(path), "pt") as f:
            embed_dim = int(f.metadata()["embed_dim"])
        t = load_file(str(path))
        return cls(t["x"], t["index"], t["episode_index"], t["frame_index"], embed_dim)

    def history(self, rows: Tensor, length: int) -> tuple[Tensor, Tensor]:
        """The ``length`` frames ending at each of ``rows`` (dataset order), with a validity
        mask; frames before an episode's start are padded with its first frame."""
        offsets = torch.arange(-length + 1, 1)
        wanted = rows.unsqueeze(-1) + offsets  # (B, length)
        start = rows - self.frame_index[rows]
        valid = wanted >= start.unsqueeze(-1)
        wanted = torch.maximum(wanted, start.unsqueeze(-1))
        return self.x[wanted], valid
