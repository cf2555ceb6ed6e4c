"""The learned parts of Imagine-RL: the action-critic ensemble Q_a (Eqs. 9-12), the noise
critic Q_w (Eq. 4) and the tanh-Gaussian noise actor π_θ (Eq. 2, SAC).

Each reads the observation through its own encoder, either over pixels
(:class:`ObservationEncoder`, the paper's learned critic encoder) or over the frozen base's
observation features φ(o) (:class:`FeatureEncoder`).  An observation is a dict: the camera
keys and ``observation.state`` for the first, ``observation.base_features`` for the second."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from lerobot.utils.constants import OBS_STATE
from torch import Tensor, nn

from .attention import ConfidenceGuidedCrossAttention
from .features import ModalityTokens

#: φ(o), the frozen base's features of an observation (``FrozenNoiseSteerablePolicy.prefix_features``).
BASE_FEATURES = "observation.base_features"


def normalize(x: Tensor, eps: float = 1e-5) -> Tensor:
    """LayerNorm over the last dimension without an affine map, (..., D) → (..., D).

    Passed as explicit γ = 1 and β = 0, which give exactly the same values as none, because
    PyTorch's CPU kernel runs about twice as fast with them."""
    ones = torch.ones(x.shape[-1], dtype=x.dtype, device=x.device)
    return F.layer_norm(x, x.shape[-1:], ones, torch.zeros_like(ones), eps)


class ObservationEncoder(nn.Module):
    """Current images (shared CNN over the cameras) and state → one feature vector."""

    def __init__(self, cameras: list[str], state_dim: int, dim: int, image_size: int,
                 channels: tuple[int, ...] = (16, 32, 64)):
        super().__init__()
        self.cameras, self.image_size = list(cameras), image_size
        layers, previous = [], 3
        for width in channels:
            layers += [nn.Conv2d(previous, width, 3, stride=2, padding=1), nn.GELU()]
            previous = width
        self.cnn = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(2), nn.Flatten())
        self.project = nn.Sequential(nn.Linear(len(self.cameras) * previous * 4 + state_dim, dim), nn.LayerNorm(dim))

    def forward(self, observation: dict[str, Tensor]) -> Tensor:
        views = []
        for camera in self.cameras:
            image = observation[camera].float()
            if image.shape[-2:] != (self.image_size, self.image_size):
                image = F.interpolate(image, size=(self.image_size,) * 2, mode="bilinear", align_corners=False)
            views.append(self.cnn(image * 2.0 - 1.0))
        return self.project(torch.cat([*views, observation[OBS_STATE].float()], dim=-1))


class FeatureEncoder(nn.Module):
    """The frozen base's features φ(o) (N, base_dim) → one feature vector (N, dim):
    LayerNorm, Linear, LayerNorm."""

    def __init__(self, base_dim: int, dim: int):
        super().__init__()
        self.project = nn.Sequential(nn.LayerNorm(base_dim), nn.Linear(base_dim, dim), nn.LayerNorm(dim))

    def forward(self, observation: dict[str, Tensor]) -> Tensor:
        """The first LayerNorm's affine map γ ⊙ x̂ + β is folded into the Linear, W (γ ⊙ x̂ + β) + b
        = (W diag γ) x̂ + (W β + b): φ(o) learns nothing, so x̂ needs no gradient and the
        backward pass is one product instead of two."""
        first, linear, last = self.project
        normalized = normalize(observation[BASE_FEATURES].float(), first.eps)
        return last(F.linear(normalized, linear.weight * first.weight, torch.addmv(linear.bias, linear.weight,
                                                                                     first.bias)))


class EnsembleLinear(nn.Module):
    """n independent linear layers applied at once: (n, N, in) → (n, N, out)."""

    def __init__(self, members: int, inputs: int, outputs: int):
        super().__init__()
        bound = 1 / math.sqrt(inputs)
        self.weight = nn.Parameter(torch.empty(members, inputs, outputs).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, 1, outputs).uniform_(-bound, bound))

    def forward(self, x: Tensor) -> Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleHead(nn.Module):
    """The MLP critic head 𝒬 of Eq. 12, one per ensemble member."""

    def __init__(self, members: int, inputs: int, hidden: int):
        super().__init__()
        self.members = members
        self.layers = nn.ModuleList([EnsembleLinear(members, inputs, hidden), EnsembleLinear(members, hidden, hidden),
                                     EnsembleLinear(members, hidden, 1)])

    def forward(self, x: Tensor) -> Tensor:
        """x (N, inputs) → Q (members, N)."""
        h = x.unsqueeze(0).expand(self.members, -1, -1)
        for i, layer in enumerate(self.layers):
            h = layer(h)
            if i < len(self.layers) - 1:
                h = F.gelu(normalize(h))
        return h.squeeze(-1)


class ActionCritic(nn.Module):
    """Q_a(o, ā; h) = 𝒬([ζ, h]) with h = [c^z, c^τ, g^z, g^τ] (Eq. 12).

    ζ = (o, ā) is the current image–state feature and the flattened chunk; q = f_q(ζ)
    (Eq. 9) maps it to d = 256.  q is both the attention's query and the head's reading of
    ζ (a learned embedding of the raw pair).  With ``world_model_dims=None`` (the DSRL
    switch) h is dropped and the head sees q alone; ``world_model_dims`` names the modalities
    that get an attention (and their c^m, g^m in h), e.g. z alone without the torque branch.
    The observation encoder, f_q and the attention are shared by the ``members`` heads of
    the ensemble."""

    def __init__(self, encoder: nn.Module, feature_dim: int, chunk_numel: int, action_dim: int,
                 members: int, width: int = 256, heads: int = 4, head_dim: int = 64, hidden: int = 256,
                 world_model_dims: dict[str, int] | None = None, slots: int = 15):
        super().__init__()
        self.encoder = encoder
        self.query = nn.Sequential(nn.Linear(feature_dim + chunk_numel, width), nn.GELU(), nn.Linear(width, width))
        self.uses_world_model = world_model_dims is not None
        self.attention = nn.ModuleDict({
            name: ConfidenceGuidedCrossAttention(dim, action_dim, slots, width, heads, head_dim)
            for name, dim in (world_model_dims or {}).items()
        })
        head_inputs = width + len(self.attention) * (width + 4)
        self.head = EnsembleHead(members, head_inputs, hidden)

    def forward(self, observation: dict[str, Tensor], chunks: Tensor,
                tokens: dict[str, ModalityTokens] | None = None, encoding: Tensor | None = None) -> Tensor:
        """Q for each member: (members, N) for chunks (N, H_a, A); ``encoding``: the encoder's
        output (N, feature_dim) of ``observation`` when already computed."""
        encoding = self.encoder(observation) if encoding is None else encoding
        zeta = torch.cat([encoding, chunks.flatten(1)], dim=-1)
        query = self.query(zeta)  # q = f_q(ζ), Eq. 9
        parts = [query]
        if self.uses_world_model:
            if tokens is None:
                raise ValueError("This action critic uses the world model: pass its tokens.")
            contexts, stats = [], []
            for name, attention in self.attention.items():  # Eq. 11 per modality
                t, m = tokens[name], tokens[name].memory
                context, _ = attention(query, m.history, t.future, t.history_actions, t.future_actions,
                                       m.history_valid, m.future_valid, m.alpha)
                contexts.append(context)
                stats.append(m.statistics)
            parts += contexts + stats  # h = [c^z, c^τ, g^z, g^τ] (of the modalities read)
        return self.head(torch.cat(parts, dim=-1))


class NoiseCritic(nn.Module):
    """Q_w(o, w): distilled from the action critic (Eq. 4)."""

    def __init__(self, encoder: nn.Module, feature_dim: int, latent_dim: int, hidden: int = 256):
        super().__init__()
        self.encoder = encoder
        self.head = nn.Sequential(nn.Linear(feature_dim + latent_dim, hidden), nn.LayerNorm(hidden), nn.GELU(),
                                  nn.Linear(hidden, hidden), nn.LayerNorm(hidden), nn.GELU(), nn.Linear(hidden, 1))

    def forward(self, observation: dict[str, Tensor], latent: Tensor, encoding: Tensor | None = None) -> Tensor:
        """Q_w (N,) of latents (N, *latent_shape); ``encoding``: the encoder's output
        (N, feature_dim) of ``observation`` when already computed."""
        encoding = self.encoder(observation) if encoding is None else encoding
        return self.head(torch.cat([encoding, latent.flatten(1)], dim=-1)).squeeze(-1)


class NoiseActor(nn.Module):
    """π_θ(w | o): a Gaussian squashed by tanh and scaled to ``bound`` (SAC)."""

    LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0

    def __init__(self, encoder: nn.Module, feature_dim: int, latent_shape: tuple[int, ...],
                 bound: float, hidden: int = 256):
        super().__init__()
        self.encoder, self.latent_shape, self.bound = encoder, tuple(latent_shape), bound
        latent_dim = math.prod(latent_shape)
        self.trunk = nn.Sequential(nn.Linear(feature_dim, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU())
        self.mean = nn.Linear(hidden, latent_dim)
        self.log_std = nn.Linear(hidden, latent_dim)

    def forward(self, observation: dict[str, Tensor], deterministic: bool = False) -> tuple[Tensor, Tensor]:
        """A latent w (N, *latent_shape) and its log-probability (N,) (zeros if deterministic)."""
        h = self.trunk(self.encoder(observation))
        mean = self.mean(h)
        if deterministic:
            w = self.bound * torch.tanh(mean)
            return w.view(-1, *self.latent_shape), torch.zeros(mean.shape[0], device=mean.device)
        log_std = self.log_std(h).clamp(self.LOG_STD_MIN, self.LOG_STD_MAX)
        u = mean + log_std.exp() * torch.randn_like(mean)
        w = self.bound * torch.tanh(u)
        gaussian = (-0.5 * ((u - mean) / log_std.exp()).pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        squash = (torch.log(self.bound * (1 - torch.tanh(u).pow(2)) + 1e-6)).sum(-1)
        return w.view(-1, *self.latent_shape), gaussian - squash
