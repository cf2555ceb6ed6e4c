"""``lerobot-imagine encode-latents``: encode a dataset once with a frozen VTLWM.

    lerobot-imagine encode-latents --world_model_path=<checkpoint>/pretrained_model \\
        --dataset_root=data/buffer --output=data/buffer/latents/vtlwm.safetensors
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import draccus
import torch

from lerobot_imagine.base_policies import resolve_pretrained_path
from lerobot_imagine.policies.vtlwm import VTLWMPolicy
from lerobot_imagine.policies.vtlwm.latents import FrozenLatents, encode_dataset
from lerobot_imagine.world_model_eval import load_dataset


@dataclass
class EncodeLatentsConfig:
    world_model_path: Path = Path("outputs/vtlwm/checkpoints/last/pretrained_model")
    dataset_root: str = "data/buffer"
    #: Default: <dataset_root>/latents/vtlwm.safetensors
    output: Path | None = None
    batch_size: int = 64
    device: str = "cpu"


def main() -> None:
    logging.basicConfig(level=logging.WARNING)
    cfg = draccus.parse(config_class=EncodeLatentsConfig)
    policy = VTLWMPolicy.from_pretrained(resolve_pretrained_path(cfg.world_model_path))
    policy = policy.to(torch.device(cfg.device)).eval()
    dataset = load_dataset(cfg.dataset_root)
    tensors = encode_dataset(policy, dataset, batch_size=cfg.batch_size)
    latents = FrozenLatents(tensors["x"], tensors["index"], tensors["episode_index"], tensors["frame_index"],
                            policy.config.embed_dim)
    output = cfg.output or Path(cfg.dataset_root) / "latents" / "vtlwm.safetensors"
    latents.save(output, world_model=str(cfg.world_model_path), dataset=str(cfg.dataset_root))
    print(f"encoded {len(latents.x)} frames into {tuple(latents.x.shape)} latents at {output}")


if __name__ == "__main__":
    main()
