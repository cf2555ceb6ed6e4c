"""Frozen base policies steered through their noise (paper Eq. 1), and the noise
parameterizations the noise actor uses.

``load_frozen_base(path)`` loads any supported LeRobot policy (``flow_base``, ``pi0``,
``pi05``, ``smolvla``) from a local folder or a hub id as a
:class:`FrozenNoiseSteerablePolicy`."""

from .flow_base import FlowBaseNoisePolicy
from .frozen import FrozenNoiseSteerablePolicy
from .loading import ADAPTERS, load_frozen_base, resolve_pretrained_path
from .noise import (
    PARAMETERIZATIONS,
    FullChunkNoise,
    KnotNoise,
    NoiseParameterization,
    NoiseParameterizationConfig,
    RepeatedRowNoise,
    SteeredSubspaceNoise,
    make_noise_parameterization,
)
from .pi0 import Pi0NoisePolicy, Pi05NoisePolicy
from .smolvla import SmolVLANoisePolicy

__all__ = [
    "ADAPTERS",
    "PARAMETERIZATIONS",
    "FlowBaseNoisePolicy",
    "FrozenNoiseSteerablePolicy",
    "FullChunkNoise",
    "KnotNoise",
    "NoiseParameterization",
    "NoiseParameterizationConfig",
    "Pi0NoisePolicy",
    "Pi05NoisePolicy",
    "RepeatedRowNoise",
    "SmolVLANoisePolicy",
    "SteeredSubspaceNoise",
    "load_frozen_base",
    "make_noise_parameterization",
    "resolve_pretrained_path",
]
