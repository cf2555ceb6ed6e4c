"""Residual confidence (paper Eq. 10) and the reliability statistics g^m of Eq. 12.

For one modality m, the previous window's predictions P^prev are aligned with the observed
history X^hist (same timestamps); slot j is the j-th step of that earlier rollout, and its
residual R_j = X^hist_j − P^prev_j says how well the world model predicts j steps ahead.
With E(x) = ||x||² / D:

    ρ_j = E(R_j) / (½ [E(X^hist_j) + E(P^prev_j)] + ε),     α_j = max(α_min, exp(−β ρ_j))

A slot whose residual is unavailable (no earlier window: the start of an episode) gets
α = α_min and ρ = 4.  α_j then discounts the attention weight of future token j.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

UNAVAILABLE_RHO = 4.0


def mean_energy(x: Tensor) -> Tensor:
    """E_m(x) = ||x||² / D_m over the last dimension."""
    return x.pow(2).mean(dim=-1)


@dataclass(frozen=True)
class ResidualConfidence:
    """Eq. 10 with the paper's constants (ε = 1e-6, β = 1, α_min = 0.05)."""

    beta: float = 1.0
    alpha_min: float = 0.05
    eps: float = 1e-6

    def __call__(self, history: Tensor, previous: Tensor, available: Tensor) -> tuple[Tensor, Tensor]:
        """history, previous: (..., J, D) aligned slots; available: (..., J) bool.

        Returns α and ρ, each (..., J)."""
        residual = history - previous
        rho = mean_energy(residual) / (0.5 * (mean_energy(history) + mean_energy(previous)) + self.eps)
        alpha = torch.exp(-self.beta * rho).clamp(min=self.alpha_min)
        alpha = torch.where(available, alpha, torch.full_like(alpha, self.alpha_min))
        rho = torch.where(available, rho, torch.full_like(rho, UNAVAILABLE_RHO))
        return alpha, rho


def reliability_statistics(alpha: Tensor, rho: Tensor, valid: Tensor) -> Tensor:
    """g^m (Eq. 12): mean, min and max of α and the mean of ρ over the valid future slots,
    (..., 4); zeros where no slot is valid."""
    count = valid.sum(dim=-1)
    any_valid = count > 0
    denominator = count.clamp(min=1)
    mean_alpha = (alpha * valid).sum(-1) / denominator
    min_alpha = torch.where(valid, alpha, torch.full_like(alpha, float("inf"))).amin(-1)
    max_alpha = torch.where(valid, alpha, torch.full_like(alpha, float("-inf"))).amax(-1)
    mean_rho = (rho * valid).sum(-1) / denominator
    stats = torch.stack([mean_alpha, min_alpha, max_alpha, mean_rho], dim=-1)
    return torch.where(any_valid[..., None], stats, torch.zeros_like(stats))
