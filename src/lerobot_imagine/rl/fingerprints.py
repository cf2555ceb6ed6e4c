"""Content fingerprints of what a run's files are made from: a model's weights, wherever
it is stored (a moved or copied folder keeps its fingerprint), and a replay buffer's
episodes."""

from __future__ import annotations

import hashlib

import numpy as np
import torch
from lerobot.datasets import LeRobotDataset

#: The columns the world-model inputs are cut from: the frames' executed actions and
#: episode boundaries, the transitions' query rows and chunks.
FRAME_COLUMNS = ("episode_index", "frame_index", "action")
TRANSITION_COLUMNS = ("index", "query.frame", "query.steps", "action")


def weights_fingerprint(module: torch.nn.Module) -> str:
    """A hash of every tensor of ``module``'s state dict (names, dtypes, shapes, values)."""
    digest = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        flat = tensor.detach().to("cpu").contiguous().reshape(-1)
        digest.update(f"{name}:{flat.dtype}:{tuple(tensor.shape)}".encode())
        digest.update(flat.view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def buffer_fingerprint(frames: LeRobotDataset, transitions: LeRobotDataset) -> str:
    """A hash of the buffer's columns that its world-model inputs depend on."""
    digest = hashlib.sha256()
    for dataset, columns in ((frames, FRAME_COLUMNS), (transitions, TRANSITION_COLUMNS)):
        table = dataset.hf_dataset.with_format("numpy").select_columns(list(columns))
        for column in columns:
            digest.update(column.encode())
            digest.update(np.ascontiguousarray(table[column]).tobytes())
    return digest.hexdigest()
