"""Load a trained LeRobot policy as a frozen, noise-steerable base (``base_policy_path``)."""

from __future__ import annotations

import json
from pathlib import Path

from huggingface_hub import constants as hub_constants
from huggingface_hub import repo_exists, try_to_load_from_cache
from huggingface_hub.errors import HFValidationError
from huggingface_hub.utils import validate_repo_id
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
    _check_hub_model(str(path))
    return str(path)


def _check_hub_model(repo_id: str) -> None:
    """Raise "no such folder" unless ``repo_id`` is a model on the hub (or in its cache when
    offline), so a mistyped path never reaches the hub's own errors."""
    expected = ("expected a pretrained_model folder, a lerobot-train run folder or a hub model id such as "
                "lerobot/pi0_base")
    try:
        validate_repo_id(repo_id)
    except HFValidationError:
        raise FileNotFoundError(f"No such folder: {repo_id} ({expected}).") from None
    if isinstance(try_to_load_from_cache(repo_id, "config.json"), str):
        return
    if hub_constants.HF_HUB_OFFLINE:
        raise FileNotFoundError(f"No such folder: {repo_id}, and no hub model {repo_id} in the local hub cache "
                                f"(HF_HUB_OFFLINE is set) ({expected}).")
    try:
        found = repo_exists(repo_id)
    except Exception as error:  # the hub unreachable: say so with the path
        raise FileNotFoundError(f"No such folder: {repo_id}, and the hub could not be asked for a model of that "
                                f"id ({type(error).__name__}: {error}).") from None
    if not found:
        raise FileNotFoundError(f"No such folder: {repo_id}, and no model {repo_id} on the hub ({expected}).")


def pretrained_policy_type(path: str | Path) -> str:
    """The LeRobot policy type of a checkpoint (local folder or hub id)."""
    path = resolve_pretrained_path(path)
    local_config = Path(path) / "config.json"
    policy_type = json.loads(local_config.read_text()).get("type") if local_config.is_file() else None
    return policy_type if policy_type is not None else PreTrainedConfig.from_pretrained(path).type


def load_frozen_base(path: str | Path, device: str | None = None) -> FrozenNoiseSteerablePolicy:
    """Load the policy at ``path`` (local folder or hub id) with its processors, frozen."""
    path = resolve_pretrained_path(path)
    policy_type = pretrained_policy_type(path)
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
