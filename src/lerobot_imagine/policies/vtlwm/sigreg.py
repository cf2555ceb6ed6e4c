"""SIGReg: Sketched Isotropic Gaussian Regularization (LeWorldModel), correct across processes.

The batch of embeddings is projected on M random unit directions; each 1-D marginal is
compared with N(0, 1) by the Epps–Pulley statistic, the weighted squared distance
between its empirical characteristic function and exp(-t²/2) on a grid of t in [0, 3]
(trapezoid weights times exp(-t²/2)), scaled by the batch size and averaged over the
directions.  It is ~0 for standard-normal embeddings and large for collapsed or shifted
ones, so it keeps the encoder from collapsing without EMA or stop-gradient.

Under data-parallel training (accelerate / DDP) every process first gathers the
embeddings of all processes, with gradients flowing back to each shard, and all
processes draw the same directions: N processes regularize the same distribution as one
process with the whole batch (the public LeWorldModel code regularizes each shard alone).
"""

from __future__ import annotations

import torch
import torch.distributed as dist
from torch import Tensor, nn


def gather_across_processes(z: Tensor) -> Tensor:
    """All processes' rows of ``z`` concatenated in rank order, differentiable."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return z
    from torch.distributed.nn.functional import all_gather

    return torch.cat(all_gather(z), dim=0)


def epps_pulley(projections: Tensor, knots: int = 17, t_max: float = 3.0) -> Tensor:
    """Epps–Pulley statistic of each column of ``projections`` (N, M) against N(0, 1), times N."""
    n = projections.shape[0]
    t = torch.linspace(0.0, t_max, knots, device=projections.device, dtype=projections.dtype)
    trapezoid = torch.full_like(t, t_max / (knots - 1))
    trapezoid[0] = trapezoid[-1] = trapezoid[0] / 2
    weights = trapezoid * torch.exp(-(t**2) / 2)
    tx = projections.unsqueeze(-1) * t  # (N, M, K)
    ecf_real, ecf_imag = torch.cos(tx).mean(0), torch.sin(tx).mean(0)  # (M, K)
    err = (ecf_real - torch.exp(-(t**2) / 2)) ** 2 + ecf_imag**2
    return (err * weights).sum(-1) * n  # (M,)


class SIGReg(nn.Module):
    """The regularizer, with its own step counter so every process draws the same directions."""

    def __init__(self, num_projections: int = 1024, knots: int = 17, seed: int = 0):
        super().__init__()
        self.num_projections, self.knots, self.seed = num_projections, knots, seed
        self.register_buffer("step", torch.zeros((), dtype=torch.long), persistent=False)

    def directions(self, dim: int, device, dtype) -> Tensor:
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + int(self.step))
        a = torch.randn(dim, self.num_projections, generator=generator)
        return (a / a.norm(dim=0, keepdim=True)).to(device=device, dtype=dtype)

    def forward(self, z: Tensor, mask: Tensor | None = None) -> Tensor:
        """SIGReg of the embeddings ``z`` (..., D): all leading dims are samples.

        ``mask`` (same leading shape) marks the samples to use (padded frames are left
        out).  Every process gathers all embeddings and masks before selecting, so the
        processes exchange tensors of equal shape whatever their number of valid rows.
        """
        z = z.reshape(-1, z.shape[-1])
        mask = torch.ones(len(z), dtype=torch.bool, device=z.device) if mask is None else mask.reshape(-1)
        z, mask = gather_across_processes(z), gather_across_processes(mask.to(z.dtype)) > 0.5
        if not mask.any():
            return z.sum() * 0.0  # nothing to regularize in this batch
        z = z[mask]
        value = epps_pulley(z @ self.directions(z.shape[-1], z.device, z.dtype), self.knots).mean()
        if self.training:
            self.step += 1
        return value
