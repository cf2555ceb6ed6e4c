"""Residual-confidence-guided cross-attention for one modality (paper Eq. 11).

The query q = f_q(ζ) (Eq. 9: current image-state-action, width d = 256) attends to the stacked
tokens X̃ = [H history tokens, H future-slot tokens], each a projection of the world-model
feature plus a position embedding and an embedding of the action at that step.  Scores get
an additive bias per token: 0 for a valid history token, log α_j for a valid future slot j,
−∞ for an invalid slot, so a future token's unnormalized weight is discounted by exactly
α_j.  Four heads of 64, output projection W_O, LayerNorm: c ∈ R^256.  A sequence with no
valid token gives a zero context.

How it is computed: there is one query per sample, so no token is projected to the width.
With t_j = ξ(x_j) + p_j + W_a a_j + b_a, head h's score q_h·(W_K,h t_j + b_K,h) is
(W_ξᵀ u_h)·x_j + u_h·p_j + (W_aᵀ u_h)·a_j plus a constant per (sample, head), which the
softmax cancels, with u_h = W_K,hᵀ q_h.  The weights sum to one, so the value
Σ_j w_hj (W_V,h t_j + b_V,h) is W_V,h t̄_h + b_V,h with the weighted token
t̄_h = ξ(Σ_j w_hj x_j) + Σ_j w_hj p_j + W_a(Σ_j w_hj a_j) + b_a.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class ConfidenceGuidedCrossAttention(nn.Module):
    def __init__(self, feature_dim: int, action_dim: int, slots: int, width: int = 256, heads: int = 4,
                 head_dim: int = 64):
        super().__init__()
        self.heads, self.head_dim, self.slots = heads, head_dim, slots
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
        """B (Eq. 11): 0 for valid history, log α_j for valid future slot j, −∞ if invalid."""
        history = torch.zeros(history_valid.shape, dtype=alpha.dtype, device=alpha.device)
        history = history.masked_fill(~history_valid, float("-inf"))
        future = alpha.clamp(min=1e-30).log().masked_fill(~future_valid, float("-inf"))
        return torch.cat([history, future], dim=-1)

    def forward(self, query: Tensor, history: Tensor, future: Tensor, history_actions: Tensor,
                future_actions: Tensor, history_valid: Tensor, future_valid: Tensor,
                alpha: Tensor) -> tuple[Tensor, Tensor]:
        """query (N, 256); history (N, S, D), future (N, F, D) with F ≤ S future slots
        (slots F..S−1, if any, are padding: invalid); history_actions (N, S, A),
        future_actions (N, F, A); history_valid (N, S), future_valid (N, F) bool; alpha (N, F)
        confidence of each future slot.  Returns c (N, 256) and the attention weights
        (N, heads, 2S), zero for the padding slots."""
        n, slots, future_slots = history.shape[0], history.shape[1], future.shape[1]
        if slots != self.slots or future_slots > slots:
            raise ValueError(f"The attention was built for {self.slots} history and up to {self.slots} future "
                             f"slots; got history {tuple(history.shape)} and future {tuple(future.shape)}.")
        length = slots + future_slots
        q = self.query(query).view(n, self.heads, self.head_dim)
        # u_h = W_K,hᵀ q_h / √d_h as (N, heads, width), contiguous so that the products with u
        # below are single matrix products.
        key = self.key.weight.view(self.heads, self.head_dim, -1)
        u = torch.bmm(q.transpose(0, 1), key).mul_(1 / math.sqrt(self.head_dim)).transpose(0, 1).contiguous()
        on_features = u @ self.token.weight  # (N, heads, D)
        on_actions = u @ self.action.weight  # (N, heads, A)
        position = self.position[:length]
        scores = torch.cat([on_features @ history.transpose(1, 2) + on_actions @ history_actions.transpose(1, 2),
                            on_features @ future.transpose(1, 2) + on_actions @ future_actions.transpose(1, 2)],
                           dim=-1)  # (N, heads, S + F)
        scores = scores + u @ position.T + self.bias(history_valid, future_valid, alpha)[:, None, :]
        any_valid = (history_valid.any(-1) | future_valid.any(-1))[:, None, None]
        every_row_valid = bool(any_valid.all())
        if every_row_valid:
            weights = scores.softmax(dim=-1)
        else:  # rows with no valid token: zero weights and, below, a zero context
            weights = torch.where(any_valid, scores, torch.zeros_like(scores)).softmax(dim=-1)
            weights = torch.where(any_valid, weights, torch.zeros_like(weights))
        on_history, on_future = weights[..., :slots], weights[..., slots:]
        mean_features = on_history @ history + on_future @ future  # (N, heads, D)
        mean_actions = on_history @ history_actions + on_future @ future_actions  # (N, heads, A)
        mean_tokens = self.token(mean_features) + weights @ position + self.action(mean_actions)  # (N, heads, width)
        value = self.value.weight.view(self.heads, self.head_dim, -1)
        heads = torch.baddbmm(self.value.bias.view(self.heads, 1, self.head_dim), mean_tokens.transpose(0, 1),
                              value.transpose(1, 2))  # (heads, N, head_dim)
        context = self.norm(self.out(heads.transpose(0, 1).reshape(n, self.heads * self.head_dim)))
        if not every_row_valid:
            context = torch.where(any_valid[:, 0], context, torch.zeros_like(context))
        if future_slots < slots:
            weights = torch.cat([weights, weights.new_zeros(n, self.heads, slots - future_slots)], dim=-1)
        return context, weights
