"""Load a trained LeRobot policy as a frozen, noise-steerable base (``base_policy_path``)."""

from __future__ import annotations

import json
from pathlib import Path

from lerobot.configs import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors

from .flow_base import FlowBaseNoisePolicy
from .frozen import FrozenNoiseSteerablePolicy
from .pi0 import Pi0NoisePolicy, Pi05NoisePolicy
from .smolvla import SmolVLANoisePolicy

ADAPTERS: dict[str, type[FrozenNoiseSteerablePolicy]] = {
    cls.policy_type: cls for cls in (FlowBaseNoisePolicy, Pi0NoisePolicy, Pi05NoisePolicy, SmolVLANoisePolicy)
}


def resolve_pretrained_path(path: str | Path) -> str:
    """A ``pretrained_model`` folder, a training run's output folder (its last checkpoint is
    used), or a hub id (returned unchanged)."""
    local = Path(path)
    for candidate in (local, local / "pretrained_model", local / "checkpoints" / "last" / "pretrained_model"):
        if (candidate / "config.json").is_file():
            return str(candidate)
    if local.exists():
        raise FileNotFoundError(f"No policy config.json in {local} (nor in its pretrained_model or "
                                f"checkpoints/last/pretrained_model).")
    return str(path)


def load_frozen_base(path: str | Path, device: str | None = None) -> FrozenNoiseSteerablePolicy:
    """Load the policy at ``path`` (local folder or hub id) with its processors, frozen."""
    path = resolve_pretrained_path(path)
    local_config = Path(path) / "config.json"
    policy_type = json.loads(local_config.read_text()).get("type") if local_config.is_file() else None
    if policy_type is None:
        policy_type = PreTrainedConfig.from_pretrained(path).type
    if policy_type not in ADAPTERS:
        raise ValueError(f"Policy type {policy_type!r} at {path} cannot be steered through its noise; "
                         f"supported types: {sorted(ADAPTERS)}.")
    config = PreTrainedConfig.from_pretrained(path)
    if device is not None:
        config.device = device
    policy = get_policy_class(config.type).from_pretrained(path, config=config)
    preprocessor, postprocessor = make_pre_post_processors(
        config, pretrained_path=path,
        preprocessor_overrides={"device_processor": {"device": config.device}},
    )
    return ADAPTERS[config.type](policy, preprocessor, postprocessor)
