"""Frozen base policies steered through their noise (paper Eq. 1), and the noise
parameterizations the noise actor uses."""

from .noise import (
    PARAMETERIZATIONS,
    FullChunkNoise,
    KnotNoise,
    NoiseParameterization,
    RepeatedRowNoise,
    make_noise_parameterization,
)

__all__ = [
    "PARAMETERIZATIONS",
    "FullChunkNoise",
    "KnotNoise",
    "NoiseParameterization",
    "RepeatedRowNoise",
    "make_noise_parameterization",
]
