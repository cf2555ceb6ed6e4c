"""``lerobot-imagine prepare-buffer``: the world-model inputs of every transition, once.

Encodes the buffer's frame stream with the frozen VTLWM (per-frame latents, no video
windows at training time), then cuts each transition's history, previous-window rollout
and executed-chunk future for o_t and o_{t+1}
(:func:`~lerobot_imagine.rl.world_model_inputs.world_model_inputs`), and writes them to
``<buffer>/world_model_inputs.safetensors``, rows in transition order with the
transitions' ``index``.  ``imagine_rl`` reads them by index
(``--policy.world_model_inputs_path``).

    lerobot-imagine prepare-buffer --buffer=outputs/rl/buffer --world_model_path=outputs/vtlwm
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import draccus
import torch
from lerobot.datasets import LeRobotDataset
from safetensors.torch import save_file
from tqdm import tqdm

from lerobot_imagine.base_policies import resolve_pretrained_path
from lerobot_imagine.policies.vtlwm import VTLWMPolicy
from lerobot_imagine.policies.vtlwm.latents import encode_dataset

from .world_model_inputs import world_model_inputs

FILE_NAME = "world_model_inputs.safetensors"


def _column(dataset: LeRobotDataset, key: str) -> torch.Tensor:
    return torch.stack([torch.as_tensor(v) for v in dataset.hf_dataset.with_format(None)[key]]).float()


@torch.no_grad()
def prepare_world_model_inputs(buffer: str | Path, world_model: VTLWMPolicy, horizon: int = 10,
                               batch_size: int = 256, repo_prefix: str = "local/buffer") -> Path:
    buffer = Path(buffer)
    frames = LeRobotDataset(f"{repo_prefix}_frames", root=buffer / "frames")
    transitions = LeRobotDataset(f"{repo_prefix}_transitions", root=buffer / "transitions")
    encoded = encode_dataset(world_model.eval(), frames)
    latents, frame_index = encoded["x"], encoded["frame_index"]
    actions = _column(frames, "action")
    rows = _column(transitions, "query.frame").long().reshape(-1)
    steps = _column(transitions, "query.steps").long().reshape(-1)
    chunks = _column(transitions, "action")
    parts: dict[str, list[torch.Tensor]] = {}
    for start in tqdm(range(0, len(rows), batch_size), desc="world-model inputs", leave=False):
        part = slice(start, start + batch_size)
        current = world_model_inputs(world_model, latents, actions, frame_index, rows[part], horizon, chunks[part])
        following = world_model_inputs(world_model, latents, actions, frame_index, rows[part] + steps[part], horizon)
        for key, value in [*current.items(), *((f"next.{k}", v) for k, v in following.items())]:
            parts.setdefault(key, []).append(value)
    tensors = {key: torch.cat(values).contiguous() for key, values in parts.items()}
    tensors["index"] = _column(transitions, "index").long().reshape(-1)
    path = buffer / FILE_NAME
    save_file(tensors, str(path), metadata={"horizon": str(horizon), "history": str(world_model.config.history)})
    print(f"world-model inputs of {len(rows)} transitions ({frames.num_frames} frames encoded) in {path}")
    return path


@dataclass
class PrepareBufferConfig:
    buffer: Path = Path("outputs/rl/buffer")
    world_model_path: str = "outputs/vtlwm"
    horizon: int = 10
    device: str = "cpu"


def main() -> None:
    cfg = draccus.parse(config_class=PrepareBufferConfig)
    world_model = VTLWMPolicy.from_pretrained(resolve_pretrained_path(cfg.world_model_path)).to(cfg.device)
    prepare_world_model_inputs(cfg.buffer, world_model, cfg.horizon)


if __name__ == "__main__":
    main()
