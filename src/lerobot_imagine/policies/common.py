"""What the project's policy configurations share."""

from __future__ import annotations

from lerobot.configs import FeatureType, NormalizationMode


def selected_cameras(config) -> list[str]:
    """``config.camera_keys`` when set, else every image feature of the dataset."""
    available = [k for k, ft in config.input_features.items() if ft.type is FeatureType.VISUAL]
    return list(config.camera_keys) if config.camera_keys else available


def identity_normalization() -> dict[str, NormalizationMode]:
    """No normalization by the processor (for policies that normalize inside the model or
    need none)."""
    return {"VISUAL": NormalizationMode.IDENTITY, "STATE": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY}
