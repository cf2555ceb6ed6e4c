"""The world-model inputs of every transition, once (the command line is
``lerobot-imagine prepare-buffer``, :mod:`lerobot_imagine.commands.prepare_buffer`).

Encodes the buffer's frame stream with the frozen VTLWM (per-frame latents, no video
windows at training time), then cuts each transition's history, previous-window rollout
and executed-chunk future for o_t and o_{t+1}
(:func:`~lerobot_imagine.rl.world_model_inputs.world_model_inputs`), and writes them to
``<buffer>/world_model_inputs.safetensors``, rows in transition order with the
transitions' ``index``.  ``imagine_rl`` reads them by index
(``--policy.world_model_inputs_path``).  The file's metadata holds fingerprints of the
buffer and of the world model it was made from, so a stale file is known as stale
(:func:`world_model_inputs_are_current`).

    lerobot-imagine prepare-buffer --buffer=outputs/rl/buffer --world_model_path=outputs/vtlwm
"""

from __future__ import annotations

from pathlib import Path

import torch
from lerobot.datasets import LeRobotDataset
from safetensors import safe_open
from safetensors.torch import save_file
from tqdm import tqdm

from lerobot_imagine.dataset_keys import NEXT_PREFIX
from lerobot_imagine.frozen_bases.loading import pretrained_policy_type, resolve_pretrained_path
from lerobot_imagine.policies.imagine_rl.world_model_inputs import world_model_inputs
from lerobot_imagine.policies.vtlwm import VTLWMPolicy
from lerobot_imagine.policies.vtlwm.latents import encode_dataset

from .fingerprints import buffer_fingerprint, weights_fingerprint

FILE_NAME = "world_model_inputs.safetensors"


def _column(dataset: LeRobotDataset, key: str) -> torch.Tensor:
    return torch.stack([torch.as_tensor(v) for v in dataset.hf_dataset.with_format(None)[key]]).float()


def open_buffer(buffer: Path, repo_prefix: str = "local/buffer") -> tuple[LeRobotDataset, LeRobotDataset]:
    """The buffer's frame and transition datasets; "no replay buffer" when they are missing
    (nothing is looked up on the hub, nothing is created)."""
    missing = [name for name in ("frames", "transitions") if not (buffer / name / "meta" / "info.json").is_file()]
    if missing:
        raise FileNotFoundError(f"No replay buffer at {buffer}: {' and '.join(missing)} missing (expected the "
                                f"frames/ and transitions/ LeRobotDatasets that lerobot-imagine train writes).")
    return (LeRobotDataset(f"{repo_prefix}_frames", root=buffer / "frames"),
            LeRobotDataset(f"{repo_prefix}_transitions", root=buffer / "transitions"))


def _fingerprints(frames: LeRobotDataset, transitions: LeRobotDataset, world_model: VTLWMPolicy) -> dict[str, str]:
    return {"horizon": str(world_model.config.horizon), "history": str(world_model.config.history),
            "buffer": buffer_fingerprint(frames, transitions), "world_model": weights_fingerprint(world_model)}


def world_model_inputs_are_current(buffer: str | Path, world_model: VTLWMPolicy, repo_prefix: str = "local/buffer") -> bool:
    """Whether ``<buffer>/world_model_inputs.safetensors`` was made from this buffer, as it
    is now, and this world model."""
    path = Path(buffer) / FILE_NAME
    if not path.is_file():
        return False
    with safe_open(str(path), "pt") as stored:
        metadata = stored.metadata() or {}
    wanted = _fingerprints(*open_buffer(Path(buffer), repo_prefix), world_model)
    return all(metadata.get(key) == value for key, value in wanted.items())


@torch.no_grad()
def prepare_world_model_inputs(buffer: str | Path, world_model: VTLWMPolicy, batch_size: int = 256,
                               repo_prefix: str = "local/buffer") -> Path:
    """Every transition's world-model inputs, over the world model's H_f (``horizon``), into
    ``<buffer>/world_model_inputs.safetensors`` (with the fingerprints it was made from)."""
    buffer = Path(buffer)
    horizon = world_model.config.horizon
    frames, transitions = open_buffer(buffer, repo_prefix)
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
        for key, value in [*current.items(), *((NEXT_PREFIX + k, v) for k, v in following.items())]:
            parts.setdefault(key, []).append(value)
    tensors = {key: torch.cat(values).contiguous() for key, values in parts.items()}
    tensors["index"] = _column(transitions, "index").long().reshape(-1)
    path = buffer / FILE_NAME
    save_file(tensors, str(path), metadata=_fingerprints(frames, transitions, world_model))
    print(f"world-model inputs of {len(rows)} transitions ({frames.num_frames} frames encoded) in {path}")
    return path


def check_world_model_type(path: str) -> None:
    """Refuse, by name, a checkpoint of another policy type given as the world model."""
    policy_type = pretrained_policy_type(path)
    if policy_type != "vtlwm":
        raise ValueError(f"The world model {path} is a {policy_type} checkpoint; expected a vtlwm checkpoint "
                         f"(lerobot-train --policy.type=vtlwm).")


def load_world_model(path: str, device: str) -> VTLWMPolicy:
    """The frozen VTLWM at ``path`` (a local folder or a hub id)."""
    check_world_model_type(path)
    return VTLWMPolicy.from_pretrained(resolve_pretrained_path(path)).to(device)
