"""Residual-confidence-guided cross-attention for one modality (paper Eqs. 7-8).

The query q = f_q(ζ) (current image-state-action, width d = 256) attends to the stacked
tokens X̃ = [H history tokens, H future-slot tokens], each a projection of the world-model
feature plus a position embedding and an embedding of the action at that step.  Scores get
an additive bias per token: 0 for a valid history token, log α_j for a valid future slot j,
−∞ for an invalid slot, so a future token's unnormalized weight is discounted by exactly
α_j.  Four heads of 64, output projection W_O, LayerNorm: c ∈ R^256.  A sequence with no
valid token gives a zero context.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class ConfidenceGuidedCrossAttention(nn.Module):
    def __init__(self, feature_dim: int, action_dim: int, slots: int, width: int = 256, heads: int = 4,
                 head_dim: int = 64):
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        self.token = nn.Linear(feature_dim, width)  # ξ: projects X^hist and X^fut
        self.action = nn.Linear(action_dim, width)
        self.position = nn.Parameter(torch.randn(2 * slots, width) * 0.02)
        self.query = nn.Linear(width, heads * head_dim)  # W_Q
        self.key = nn.Linear(width, heads * head_dim)  # W_K
        self.value = nn.Linear(width, heads * head_dim)  # W_V
        self.out = nn.Linear(heads * head_dim, width)  # W_O
        self.norm = nn.LayerNorm(width)

    @staticmethod
    def bias(history_valid: Tensor, future_valid: Tensor, alpha: Tensor) -> Tensor:
        """B (Eq. 8): 0 for valid history, log α_j for valid future slot j, −∞ if invalid."""
        history = torch.zeros(history_valid.shape, dtype=alpha.dtype, device=alpha.device)
        history = history.masked_fill(~history_valid, float("-inf"))
        future = alpha.clamp(min=1e-30).log().masked_fill(~future_valid, float("-inf"))
        return torch.cat([history, future], dim=-1)

    def forward(self, query: Tensor, history: Tensor, future: Tensor, history_actions: Tensor,
                future_actions: Tensor, history_valid: Tensor, future_valid: Tensor,
                alpha: Tensor) -> tuple[Tensor, Tensor]:
        """query (N, 256); history, future (N, S, D); *_actions (N, S, A); *_valid (N, S) bool;
        alpha (N, S) confidence of each future slot.  Returns c (N, 256) and the attention
        weights (N, heads, 2S)."""
        tokens = self.token(torch.cat([history, future], dim=1))
        tokens = tokens + self.position + self.action(torch.cat([history_actions, future_actions], dim=1))
        n, length = tokens.shape[:2]
        q = self.query(query).view(n, self.heads, 1, self.head_dim)
        k = self.key(tokens).view(n, length, self.heads, self.head_dim).transpose(1, 2)
        v = self.value(tokens).view(n, length, self.heads, self.head_dim).transpose(1, 2)
        scores = q @ k.transpose(-1, -2) / math.sqrt(self.head_dim)  # (N, heads, 1, 2S)
        scores = scores + self.bias(history_valid, future_valid, alpha)[:, None, None, :]
        any_valid = (history_valid.any(-1) | future_valid.any(-1))[:, None, None, None]
        weights = torch.where(any_valid, scores, torch.zeros_like(scores)).softmax(dim=-1)
        weights = torch.where(any_valid, weights, torch.zeros_like(weights))
        heads = (weights @ v).transpose(1, 2).reshape(n, self.heads * self.head_dim)
        context = self.norm(self.out(heads))
        return torch.where(any_valid[:, 0, 0], context, torch.zeros_like(context)), weights[:, :, 0]
