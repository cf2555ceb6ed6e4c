"""Residual confidence (Eq. 10), confidence-guided cross-attention (Eqs. 9 and 11) and the
reliability statistics (Eq. 12), against hand-computed values."""

import math

import pytest
import torch

from lerobot_imagine.policies.imagine_rl.attention import ConfidenceGuidedCrossAttention
from lerobot_imagine.policies.imagine_rl.confidence import ResidualConfidence, mean_energy, reliability_statistics


def test_residual_confidence_matches_hand_computed_values():
    history = torch.tensor([[[1.0, 1.0], [2.0, 0.0], [0.0, 0.0], [3.0, 4.0]]])
    previous = torch.tensor([[[1.0, 1.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]])
    available = torch.tensor([[True, True, True, False]])
    alpha, rho = ResidualConfidence()(history, previous, available)
    # slot 0: perfect prediction → ρ = 0, α = 1.
    # slot 1: E(R) = 4/2 = 2, E(X) = 2, E(P) = 0 → ρ = 2 / (1 + 1e-6), α = e^-ρ.
    # slot 2: everything zero → ρ = 0 / ε = 0, α = 1.
    # slot 3: unavailable → α = α_min = 0.05, ρ = 4.
    expected_rho = torch.tensor([[0.0, 2.0 / (1.0 + 1e-6), 0.0, 4.0]])
    torch.testing.assert_close(rho, expected_rho)
    torch.testing.assert_close(alpha, torch.tensor([[1.0, math.exp(-2.0 / (1 + 1e-6)), 1.0, 0.05]]))


def test_confidence_floor_and_sensitivity():
    history, previous = torch.tensor([[[10.0]]]), torch.tensor([[[-10.0]]])  # ρ = 400/100 = 4
    alpha, rho = ResidualConfidence()(history, previous, torch.tensor([[True]]))
    assert rho.item() == pytest.approx(4.0, rel=1e-5)
    assert alpha.item() == pytest.approx(0.05)  # e^-4 = 0.018 < α_min
    alpha, _ = ResidualConfidence(beta=0.5)(history, previous, torch.tensor([[True]]))
    assert alpha.item() == pytest.approx(math.exp(-2.0), rel=1e-5)
    assert mean_energy(torch.tensor([3.0, 4.0])).item() == pytest.approx(12.5)


def test_reliability_statistics_over_valid_slots_and_zeros_when_none():
    alpha = torch.tensor([[0.5, 1.0, 0.2, 0.9], [0.3, 0.3, 0.3, 0.3]])
    rho = torch.tensor([[1.0, 0.0, 3.0, 9.0], [4.0, 4.0, 4.0, 4.0]])
    valid = torch.tensor([[True, True, True, False], [False, False, False, False]])
    g = reliability_statistics(alpha, rho, valid)
    torch.testing.assert_close(g[0], torch.tensor([1.7 / 3, 0.2, 1.0, 4.0 / 3]))
    torch.testing.assert_close(g[1], torch.zeros(4))


def make_attention(feature_dim=6, action_dim=3, slots=4):
    torch.manual_seed(0)
    return ConfidenceGuidedCrossAttention(feature_dim, action_dim, slots)


def attention_inputs(n=2, slots=4, feature_dim=6, action_dim=3):
    g = torch.Generator().manual_seed(1)
    return dict(
        query=torch.randn(n, 256, generator=g),
        history=torch.randn(n, slots, feature_dim, generator=g),
        future=torch.randn(n, slots, feature_dim, generator=g),
        history_actions=torch.randn(n, slots, action_dim, generator=g),
        future_actions=torch.randn(n, slots, action_dim, generator=g),
        history_valid=torch.ones(n, slots, dtype=torch.bool),
        future_valid=torch.ones(n, slots, dtype=torch.bool),
        alpha=torch.ones(n, slots),
    )


def test_future_weights_are_discounted_exactly_by_alpha():
    attention = make_attention()
    inputs = attention_inputs()
    _, trusted = attention(**inputs)
    alpha = torch.tensor([[1.0, 0.5, 0.25, 0.05], [0.1, 1.0, 1.0, 0.7]])
    _, discounted = attention(**{**inputs, "alpha": alpha})
    # Unnormalized weights: exp(score) for history, α_j exp(score) for future slot j.
    unnormalized = trusted.clone()
    unnormalized[..., 4:] *= alpha[:, None, :]
    torch.testing.assert_close(discounted, unnormalized / unnormalized.sum(-1, keepdim=True))
    torch.testing.assert_close(discounted.sum(-1), torch.ones(2, 4))


def test_invalid_slots_get_zero_weight_and_all_invalid_gives_zero_context():
    attention = make_attention()
    inputs = attention_inputs()
    inputs["history_valid"] = torch.tensor([[True, False, True, True], [False] * 4])
    inputs["future_valid"] = torch.tensor([[True, True, False, False], [False] * 4])
    context, weights = attention(**inputs)
    assert torch.all(weights[0, :, [1, 6, 7]] == 0)
    assert torch.all(weights[0].sum(-1).sub(1).abs() < 1e-6)
    assert torch.all(weights[1] == 0)
    assert torch.all(context[1] == 0) and context[0].abs().sum() > 0
    assert torch.isfinite(context).all()
    # Gradients stay finite through masked rows.
    context.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in attention.parameters() if p.grad is not None)


def test_context_is_layer_normalized_width_256():
    context, weights = make_attention()(**attention_inputs())
    assert context.shape == (2, 256) and weights.shape == (2, 4, 8)
    torch.testing.assert_close(context.mean(-1), torch.zeros(2), atol=1e-5, rtol=0)
