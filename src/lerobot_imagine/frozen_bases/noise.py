"""How the noise actor's output becomes the noise a frozen flow-matching base decodes.

The base policy turns a noise chunk ε of shape (H_a, A) into an action chunk (paper
Eq. 1).  The actor need not emit the whole chunk: a parameterization maps the actor's
latent w to ε.  All three keep ε ~ N(0, I) element-wise when w ~ N(0, I), so the base
sees noise from the distribution it was trained on.

- :class:`FullChunkNoise`: w is the chunk itself, (H_a, A).
- :class:`KnotNoise`: w holds K knots over time, (K, A); ε interpolates them linearly, each
  row rescaled to unit variance, so consecutive actions get correlated noise.
- :class:`RepeatedRowNoise`: w is one row, (A,), repeated over the chunk (public DSRL code
  for π0 does this; its users report it breaks joint-space robots).
- :class:`SteeredSubspaceNoise`: w holds the coefficients of the k slowest temporal
  cosine modes, (k, A); the rest of ε is drawn fresh from N(0, I) at every call.  ε is
  exactly N(0, I) when w is, whatever w's size, so a low-dimensional actor still feeds
  the base in-distribution noise (unlike a repeated row).

``to_chunk`` is differentiable (the actor's gradient passes through it);
``from_chunk`` is its inverse on the parameterization's image (a least-squares fit; for
the steered subspace, the projection onto it).

:class:`NoiseParameterizationConfig` is the one home of the choice and its defaults: the
``imagine_rl`` policy's config (``--policy.noise_parameterization``, ``--policy.noise_knots``,
``--policy.noise_modes``) and the online loop's (``--noise_parameterization``, ...) take their
defaults from it, and :meth:`~NoiseParameterizationConfig.check_same` refuses a checkpoint
made with another parameterization than the loop's flags, naming both.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import torch
from torch import Tensor


class NoiseParameterization(abc.ABC):
    """Maps actor latents w (B, *latent_shape) to base noise chunks (B, H_a, A)."""

    name: str

    def __init__(self, horizon: int, action_dim: int):
        if horizon < 1 or action_dim < 1:
            raise ValueError(f"horizon and action_dim must be positive, got {horizon} and {action_dim}.")
        self.horizon, self.action_dim = horizon, action_dim

    @property
    @abc.abstractmethod
    def latent_shape(self) -> tuple[int, ...]:
        """Shape of one actor latent w."""

    @property
    def latent_dim(self) -> int:
        return int(torch.tensor(self.latent_shape).prod())

    @property
    def chunk_shape(self) -> tuple[int, int]:
        return (self.horizon, self.action_dim)

    def check(self, w: Tensor) -> None:
        """Refuse a latent of the wrong shape or dtype, saying what was expected."""
        if not isinstance(w, Tensor) or not torch.is_floating_point(w):
            kind = w.dtype if isinstance(w, Tensor) else type(w).__name__
            raise ValueError(f"{self.name} noise must be a floating-point tensor, got {kind}.")
        if w.dim() != 1 + len(self.latent_shape) or tuple(w.shape[1:]) != self.latent_shape:
            raise ValueError(
                f"{self.name} noise must have shape (batch, {', '.join(map(str, self.latent_shape))}), "
                f"got {tuple(w.shape)}."
            )

    def to_chunk(self, w: Tensor) -> Tensor:
        self.check(w)
        return self._to_chunk(w)

    def from_chunk(self, chunk: Tensor) -> Tensor:
        if tuple(chunk.shape[1:]) != self.chunk_shape:
            raise ValueError(f"noise chunk must have shape (batch, {self.horizon}, {self.action_dim}), "
                             f"got {tuple(chunk.shape)}.")
        return self._from_chunk(chunk)

    @abc.abstractmethod
    def _to_chunk(self, w: Tensor) -> Tensor: ...

    @abc.abstractmethod
    def _from_chunk(self, chunk: Tensor) -> Tensor: ...


class FullChunkNoise(NoiseParameterization):
    name = "full_chunk"

    @property
    def latent_shape(self) -> tuple[int, ...]:
        return (self.horizon, self.action_dim)

    def _to_chunk(self, w: Tensor) -> Tensor:
        return w

    def _from_chunk(self, chunk: Tensor) -> Tensor:
        return chunk


class KnotNoise(NoiseParameterization):
    name = "knots"

    def __init__(self, horizon: int, action_dim: int, knots: int = 4):
        super().__init__(horizon, action_dim)
        if not 2 <= knots <= horizon:
            raise ValueError(f"knots must be between 2 and the horizon {horizon}, got {knots}.")
        self.knots = knots
        # Linear interpolation weights from K knots (evenly spaced, ends included) to H_a
        # steps, each row scaled to unit norm so ε keeps unit variance.
        position = torch.linspace(0, knots - 1, horizon, dtype=torch.float64)
        left = position.floor().clamp(max=knots - 2).long()
        frac = position - left
        weights = torch.zeros(horizon, knots, dtype=torch.float64)
        weights[torch.arange(horizon), left] = 1 - frac
        weights[torch.arange(horizon), left + 1] += frac
        self.weights = weights / weights.norm(dim=1, keepdim=True)
        self.pseudo_inverse = torch.linalg.pinv(self.weights)

    @property
    def latent_shape(self) -> tuple[int, ...]:
        return (self.knots, self.action_dim)

    def _to_chunk(self, w: Tensor) -> Tensor:
        return torch.einsum("hk,bka->bha", self.weights.to(w), w)

    def _from_chunk(self, chunk: Tensor) -> Tensor:
        return torch.einsum("kh,bha->bka", self.pseudo_inverse.to(chunk), chunk)


class RepeatedRowNoise(NoiseParameterization):
    name = "repeated_row"

    @property
    def latent_shape(self) -> tuple[int, ...]:
        return (self.action_dim,)

    def _to_chunk(self, w: Tensor) -> Tensor:
        return w.unsqueeze(1).expand(-1, self.horizon, -1)

    def _from_chunk(self, chunk: Tensor) -> Tensor:
        return chunk.mean(dim=1)


def cosine_basis(horizon: int, modes: int) -> Tensor:
    """The first ``modes`` orthonormal DCT-II vectors over ``horizon`` steps, (H, k): mode 0
    is constant, mode j completes j half-periods over the chunk."""
    step = torch.arange(horizon, dtype=torch.float64)
    basis = torch.stack([torch.cos(torch.pi * (step + 0.5) * j / horizon) for j in range(modes)], dim=1)
    return basis / basis.norm(dim=0, keepdim=True)


class SteeredSubspaceNoise(NoiseParameterization):
    """ε = B w + (I − B Bᵀ) ξ per action column, B the (H_a, k) cosine basis and ξ ~ N(0, I)
    drawn fresh: the actor steers k × A directions and the base sees N(0, I) noise in all
    others, so ε ~ N(0, I) whenever w ~ N(0, I)."""

    name = "steered_subspace"

    def __init__(self, horizon: int, action_dim: int, modes: int = 1):
        super().__init__(horizon, action_dim)
        if not 1 <= modes <= horizon:
            raise ValueError(f"steered modes must be between 1 and the horizon {horizon}, got {modes}.")
        self.modes = modes
        self.basis = cosine_basis(horizon, modes)

    @property
    def latent_shape(self) -> tuple[int, ...]:
        return (self.modes, self.action_dim)

    def _to_chunk(self, w: Tensor) -> Tensor:
        basis = self.basis.to(w)
        fresh = torch.randn(w.shape[0], self.horizon, self.action_dim, device=w.device, dtype=w.dtype)
        outside = fresh - torch.einsum("hk,bka->bha", basis, torch.einsum("hk,bha->bka", basis, fresh))
        return torch.einsum("hk,bka->bha", basis, w) + outside

    def _from_chunk(self, chunk: Tensor) -> Tensor:
        return torch.einsum("hk,bha->bka", self.basis.to(chunk), chunk)


PARAMETERIZATIONS = {cls.name: cls for cls in (FullChunkNoise, KnotNoise, RepeatedRowNoise, SteeredSubspaceNoise)}


def make_noise_parameterization(name: str, horizon: int, action_dim: int, knots: int = 4,
                                modes: int = 1) -> NoiseParameterization:
    """``knots``: of ``knots``; ``modes``: the steered cosine modes of ``steered_subspace``."""
    if name not in PARAMETERIZATIONS:
        raise ValueError(f"Unknown noise parameterization {name!r}; choose one of {sorted(PARAMETERIZATIONS)}.")
    if name == KnotNoise.name:
        return KnotNoise(horizon, action_dim, knots)
    if name == SteeredSubspaceNoise.name:
        return SteeredSubspaceNoise(horizon, action_dim, modes)
    return PARAMETERIZATIONS[name](horizon, action_dim)


#: The defaults of ``noise_parameterization``, ``noise_knots`` and ``noise_modes`` wherever they are fields.
DEFAULT_PARAMETERIZATION = FullChunkNoise.name
DEFAULT_KNOTS = 4
DEFAULT_MODES = 1


@dataclass(frozen=True)
class NoiseParameterizationConfig:
    """Which parameterization maps the actor's latent w to ε, and its size: ``knots`` counts
    for ``knots`` only, ``modes`` for ``steered_subspace`` only.  Configs hold it as the three
    fields ``noise_parameterization``, ``noise_knots`` and ``noise_modes`` (their flags and the
    checkpoints' ``config.json`` keep those names); :meth:`of` reads them."""

    parameterization: str = DEFAULT_PARAMETERIZATION
    knots: int = DEFAULT_KNOTS
    modes: int = DEFAULT_MODES

    def __post_init__(self):
        if self.parameterization not in PARAMETERIZATIONS:
            raise ValueError(f"Unknown noise parameterization {self.parameterization!r}; choose one of "
                             f"{sorted(PARAMETERIZATIONS)}.")

    @classmethod
    def of(cls, config) -> NoiseParameterizationConfig:
        """The choice of a config with ``noise_parameterization``, ``noise_knots`` and
        ``noise_modes`` fields (an object, or a ``config.json`` read as a dict)."""
        get = config.get if isinstance(config, dict) else lambda key, default: getattr(config, key, default)
        return cls(get("noise_parameterization", DEFAULT_PARAMETERIZATION), get("noise_knots", DEFAULT_KNOTS),
                   get("noise_modes", DEFAULT_MODES))

    def fields(self) -> dict[str, str | int]:
        """The three config fields, by their names."""
        return {"noise_parameterization": self.parameterization, "noise_knots": self.knots,
                "noise_modes": self.modes}

    def build(self, horizon: int, action_dim: int) -> NoiseParameterization:
        return make_noise_parameterization(self.parameterization, horizon, action_dim, self.knots, self.modes)

    def __str__(self) -> str:
        if self.parameterization == KnotNoise.name:
            return f"{self.parameterization} with noise_knots={self.knots}"
        if self.parameterization == SteeredSubspaceNoise.name:
            return f"{self.parameterization} with noise_modes={self.modes}"
        return self.parameterization

    def check_same(self, other: NoiseParameterizationConfig, mine: str, theirs: str) -> None:
        """Refuse ``other`` when it maps w to ε differently, naming both (``mine`` and
        ``theirs`` say whose each one is)."""
        if str(self) != str(other):
            raise ValueError(f"Noise parameterizations differ: {mine} has {self}, {theirs} {other}; the actor's "
                             f"latents w of one do not decode as the other's (use the same noise_parameterization, "
                             f"noise_knots and noise_modes, or another output folder).")
