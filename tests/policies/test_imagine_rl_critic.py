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


# ---- the paper's ablations of the world-model critic (ImagineRLConfig's switches) ------------

EMBED, TORQUE, H, H_F, BASE_DIM = 32, 14, 15, 10, 16
#: The tiny critic's parameters with the full critic, as before the ablation switches existed.
FULL_CRITIC_PARAMETERS = 46
FULL_CRITIC_SIZE = 38_082


@pytest.fixture(scope="module")
def world_model():
    from support import tiny_parts

    from lerobot_imagine.policies.vtlwm import VTLWMConfig, VTLWMPolicy

    torch.manual_seed(1)
    config = VTLWMConfig(device="cpu", push_to_hub=False, image_size=32, patch_size=16, embed_dim=EMBED,
                         encoder_depth=1, encoder_heads=2, predictor_dim=32, predictor_depth=1, predictor_heads=2,
                         action_embed_dim=16)
    return VTLWMPolicy(tiny_parts.features(config, 32, torque=True)).eval()


def ablated_policy(world_model, **ablation):
    """A small imagine_rl policy over φ(o) (no base needed: the batch carries φ(o))."""
    from support import tiny_parts

    from lerobot_imagine.policies.imagine_rl import ImagineRLConfig, ImagineRLPolicy

    torch.manual_seed(2)
    config = ImagineRLConfig(device="cpu", push_to_hub=False, image_size=32, base_feature_dim=BASE_DIM,
                             world_model_embed_dim=EMBED, num_critics=2, feature_dim=32, attention_width=32,
                             attention_heads=2, attention_head_dim=16, head_hidden=32, **ablation)
    return ImagineRLPolicy(tiny_parts.features(config, 32), world_model=world_model)


def critic_batch(n=3, seed=4):
    """o's features, the executed chunks and their world-model inputs (X^fut stored, so no
    rollout changes with them); row 0 starts an episode (no earlier window)."""
    g = torch.Generator().manual_seed(seed)
    dx = EMBED + TORQUE
    history_valid = torch.ones(n, H, dtype=torch.bool)
    history_valid[0, :6] = False
    previous_valid = torch.ones(n, H_F, dtype=torch.bool)
    previous_valid[0] = False
    return {"observation.base_features": torch.randn(n, BASE_DIM, generator=g),
            "action": torch.randn(n, 30, 14, generator=g),
            "wm.history": torch.randn(n, H, dx, generator=g), "wm.history_valid": history_valid,
            "wm.history_actions": torch.randn(n, H - 1, 14, generator=g),
            "wm.previous": torch.randn(n, H_F, dx, generator=g), "wm.previous_valid": previous_valid,
            "wm.executed_future": torch.randn(n, H_F, dx, generator=g)}


def changed(batch, key, where=(...,), seed=9):
    """The batch with ``batch[key][where]`` redrawn."""
    value = batch[key].clone()
    value[where] = torch.randn(value[where].shape, generator=torch.Generator().manual_seed(seed))
    return {**batch, key: value}


def q(policy, batch):
    return policy.executed_chunk_value(batch)


def attention_weights(policy, batch, alpha=None):
    """Per modality, the critic's attention weights (N, heads, 2H) for the batch's executed
    chunks (``alpha``: the confidence to use instead of the memory's)."""
    from lerobot_imagine.policies.imagine_rl.features import WorldModelHistory

    critic, memory = policy.action_critic, WorldModelHistory.from_batch(batch)
    tokens = policy.features.tokens(memory, batch["action"], memory.executed_future)
    encoding = critic.encoder({"observation.base_features": batch["observation.base_features"]})
    query = critic.query(torch.cat([encoding, batch["action"].flatten(1)], dim=-1))
    out = {}
    with torch.no_grad():
        for name, attention in critic.attention.items():
            t, m = tokens[name], tokens[name].memory
            out[name] = attention(query, m.history, t.future, t.history_actions, t.future_actions, m.history_valid,
                                  m.future_valid, m.alpha if alpha is None else alpha)[1]
    return out, tokens


def test_the_full_critic_is_unchanged_by_the_ablation_switches(world_model):
    policy = ablated_policy(world_model)
    assert policy.config.critic_ablation.is_full
    critic = dict(policy.action_critic.named_parameters())
    assert len(critic) == FULL_CRITIC_PARAMETERS and sum(p.numel() for p in critic.values()) == FULL_CRITIC_SIZE
    assert list(policy.action_critic.attention) == ["z", "tau"] and list(policy.features.modalities) == ["z", "tau"]
    explicit = ablated_policy(world_model, confidence_guidance=True, world_model_modalities=["tau", "z"],
                              world_model_tokens="history_and_future")
    assert explicit.config.world_model_modalities == ["z", "tau"]  # kept in the order z, τ
    batch = critic_batch()
    assert torch.equal(q(policy, batch), q(explicit, batch))
    # The full critic reads every part the ablations drop: old history slots, X^fut, P^prev, τ.
    for key, where in (("wm.history", (slice(None), slice(0, H - H_F))), ("wm.executed_future", (...,)),
                       ("wm.previous", (...,)), ("wm.history", (..., slice(EMBED, None)))):
        assert not torch.allclose(q(policy, changed(batch, key, where)), q(policy, batch)), key


def test_future_only_gives_the_history_slots_no_weight(world_model):
    policy = ablated_policy(world_model, world_model_tokens="future")
    batch = critic_batch()
    weights, tokens = attention_weights(policy, batch)
    for name, w in weights.items():
        assert torch.all(w[..., :H] == 0), name
        torch.testing.assert_close(w[..., H:H + H_F].sum(-1), torch.ones(3, 2))
        # The confidence still compares X^hist with P^prev (Eq. 10): row 0 has no earlier window.
        assert torch.all(tokens[name].memory.alpha[0] == 0.05) and torch.all(tokens[name].memory.alpha[1:] > 0.05)
    # History slots older than P^prev's reach only the attention: they change nothing.
    older = changed(batch, "wm.history", (slice(None), slice(0, H - H_F)))
    assert torch.equal(q(policy, older), q(policy, batch))
    assert not torch.allclose(q(policy, changed(batch, "wm.executed_future")), q(policy, batch))


def test_history_only_gives_the_future_slots_no_weight_and_imagines_nothing(world_model):
    policy = ablated_policy(world_model, world_model_tokens="history")
    batch = critic_batch()
    weights, tokens = attention_weights(policy, batch)
    for name, w in weights.items():
        assert torch.all(w[..., H:] == 0), name
        torch.testing.assert_close(w[..., :H].sum(-1), torch.ones(3, 2))
        assert torch.all(tokens[name].memory.statistics == 0)  # g^m of no future slot
    assert torch.equal(q(policy, changed(batch, "wm.executed_future")), q(policy, batch))
    assert torch.equal(q(policy, changed(batch, "wm.previous")), q(policy, batch))
    assert not torch.allclose(q(policy, changed(batch, "wm.history")), q(policy, batch))
    # No VTLWM rollout for candidate chunks: X^fut is zeros, as the learner's tables store it.
    from lerobot_imagine.policies.imagine_rl.features import WorldModelHistory

    future = policy.features.imagine(WorldModelHistory.from_batch(batch), batch["action"])
    assert future.shape == (3, H_F, EMBED + TORQUE) and torch.all(future == 0)
    assert torch.equal(policy.executed_chunk_value({k: v for k, v in batch.items() if k != "wm.executed_future"}),
                       q(policy, batch))


def test_without_confidence_guidance_future_tokens_get_the_unbiased_softmax(world_model):
    policy = ablated_policy(world_model, confidence_guidance=False)
    batch = critic_batch()
    weights, tokens = attention_weights(policy, batch)
    unbiased, _ = attention_weights(policy, batch, alpha=torch.ones(3, H_F))
    for name, memory in ((name, t.memory) for name, t in tokens.items()):
        assert torch.all(memory.alpha == 1) and torch.all(memory.rho == 0)
        assert torch.equal(memory.statistics, torch.tensor([1.0, 1.0, 1.0, 0.0]).expand(3, 4))
        assert torch.equal(weights[name], unbiased[name]) and torch.all(weights[name][..., H:H + H_F] > 0)
    # P^prev and its validity (the residuals R_j) change nothing; the full critic reads them.
    for other in (changed(batch, "wm.previous"), {**batch, "wm.previous_valid": torch.ones(3, H_F, dtype=torch.bool)}):
        assert torch.equal(q(policy, other), q(policy, batch))
    full = ablated_policy(world_model)
    assert not torch.allclose(q(full, changed(batch, "wm.previous")), q(full, batch))


def test_without_the_torque_branch_the_critic_has_no_tau_attention_and_ignores_torque(world_model):
    policy = ablated_policy(world_model, world_model_modalities=["z"])
    names = [name for name, _ in policy.action_critic.named_parameters()]
    assert list(policy.action_critic.attention) == ["z"] and not any(".tau." in name for name in names)
    full = ablated_policy(world_model)
    # One attention fewer, and the head's first layer loses c^τ and g^τ (width + 4 inputs).
    tau_attention = sum(p.numel() for p in full.action_critic.attention["tau"].parameters())
    members, hidden, width = 2, 32, 32
    size = sum(p.numel() for p in policy.action_critic.parameters())
    assert size == FULL_CRITIC_SIZE - tau_attention - members * (width + 4) * hidden
    batch = critic_batch()
    torque = (..., slice(EMBED, None))
    for key in ("wm.history", "wm.previous", "wm.executed_future"):
        assert torch.equal(q(policy, changed(batch, key, torque)), q(policy, batch)), key
    assert not torch.allclose(q(policy, changed(batch, "wm.history", (..., slice(0, EMBED)))), q(policy, batch))
    # The torque branch alone is allowed too.
    alone = ablated_policy(world_model, world_model_modalities=["tau"])
    assert list(alone.action_critic.attention) == ["tau"]
    assert torch.equal(q(alone, changed(batch, "wm.history", (..., slice(0, EMBED)))), q(alone, batch))


@pytest.mark.parametrize(("fields", "message"), [
    ({"world_model_modalities": []}, r"world_model_modalities=\[\]: expected one or more of \['z', 'tau'\]"),
    ({"world_model_modalities": ["z", "z"]}, r"each at most once"),
    ({"world_model_modalities": ["rgb"]}, r"world_model_modalities=\['rgb'\]: expected one or more of"),
    ({"world_model_tokens": "past"}, r"world_model_tokens must be one of \['history_and_future', 'history', "
                                     r"'future'\], got 'past'"),
    ({"use_world_model": False, "confidence_guidance": False}, r"use_world_model=false \(DSRL\) has none"),
    ({"use_world_model": False, "world_model_tokens": "history"}, r"world_model_tokens=history ablates"),
])
def test_ablation_fields_are_checked_by_name(fields, message):
    from lerobot_imagine.policies.imagine_rl import ImagineRLConfig
    from lerobot_imagine.rl.online import OnlineTrainConfig

    with pytest.raises(ValueError, match=message):
        ImagineRLConfig(device="cpu", push_to_hub=False, **fields)
    with pytest.raises(ValueError, match=message):
        OnlineTrainConfig(**fields)


def test_critics_reading_the_world_model_otherwise_are_refused_naming_both():
    from lerobot_imagine.policies.imagine_rl.configuration_imagine_rl import CriticAblation

    CriticAblation(modalities=("tau", "z")).check_same(CriticAblation(), "a", "b")
    assert CriticAblation.of({"type": "imagine_rl"}) == CriticAblation()  # a checkpoint from before the switches
    assert CriticAblation.of({"world_model_modalities": ["z"]}).flags("--policy.") == [
        "--policy.confidence_guidance=true", '--policy.world_model_modalities=["z"]',
        "--policy.world_model_tokens=history_and_future"]
    with pytest.raises(ValueError, match=r"World-model critics differ: a has confidence_guidance=true, "
                                         r"world_model_modalities=\[z\], world_model_tokens=history_and_future, b "
                                         r"confidence_guidance=false, world_model_modalities=\[z,tau\]"):
        CriticAblation(modalities=("z",)).check_same(CriticAblation(confidence_guidance=False), "a", "b")


def fast_learner(world_model, **critic):
    """A FastLearner over a tiny policy whose table holds four rows with world-model inputs."""
    from lerobot.processor import make_default_pre_post_processors
    from support import tiny_parts

    from lerobot_imagine.frozen_bases import FlowBaseNoisePolicy
    from lerobot_imagine.policies.flow_base import FlowBaseConfig, FlowBasePolicy
    from lerobot_imagine.policies.imagine_rl import ImagineRLConfig, ImagineRLPolicy
    from lerobot_imagine.rl.learner import FastLearner, LearnerConfig, Transition

    torch.manual_seed(0)
    base_config = tiny_parts.features(FlowBaseConfig(device="cpu", push_to_hub=False, image_size=32), 32)
    base = FlowBaseNoisePolicy(FlowBasePolicy(base_config), *make_default_pre_post_processors(base_config, None))
    config = ImagineRLConfig(device="cpu", push_to_hub=False, image_size=32, world_model_embed_dim=EMBED,
                             num_critics=2, feature_dim=32, attention_width=32, attention_heads=2,
                             attention_head_dim=16, head_hidden=32, **critic)
    policy = ImagineRLPolicy(tiny_parts.features(config, 32), base=base, world_model=world_model)
    g = torch.Generator().manual_seed(5)

    def observation():
        return {**{f"observation.images.{c}": torch.rand(1, 3, 32, 32, generator=g) for c in tiny_parts.CAMERAS},
                "observation.state": torch.randn(1, 14, generator=g), "task": ["press the button"]}

    batch = critic_batch(4)
    inputs = {**{k: v for k, v in batch.items() if k.startswith("wm.")},
              **{"next." + k: v for k, v in critic_batch(4, seed=6).items() if k.startswith("wm.") and "future" not in k}}
    rows = [Transition(observation(), observation(), batch["action"][i], -1.0, i == 3, 0,
                       {k: v[i] for k, v in inputs.items()}) for i in range(4)]
    learner = FastLearner(policy, LearnerConfig(candidates=2, decode_batch=4), batch_size=4)
    learner.table.extend(rows)
    learner.table.refresh()
    return learner


def test_the_fast_learners_tables_imagine_nothing_for_a_history_only_critic(world_model):
    from lerobot_imagine.policies.imagine_rl.modeling_imagine_rl import CANDIDATES

    learner = fast_learner(world_model, world_model_tokens="history")
    for name in ("fresh_future", "next_future"):
        future = learner.table.columns[CANDIDATES + name]
        assert future.shape[-2:] == (H_F, EMBED + TORQUE) and torch.all(future == 0), name
    logs = learner.train(1)
    assert learner.steps == 1 and all(math.isfinite(v) for v in logs.values())


def test_the_table_stores_each_rows_confidence_and_a_step_reads_it(world_model):
    """α, ρ and g^m of o's and o''s memories are columns of the table, computed once per row,
    and a step over them computes exactly what a step that computes them does."""
    from lerobot_imagine.dataset_keys import NEXT_PREFIX
    from lerobot_imagine.policies.imagine_rl.features import REMEMBERED_PREFIX, WorldModelHistory

    learner = fast_learner(world_model)
    policy, columns = learner.policy, learner.table.columns
    for prefix in ("", NEXT_PREFIX):
        memory = WorldModelHistory.from_batch(columns, prefix)
        assert sorted(memory.remembered) == sorted(f"{m}.{f}" for m in ("z", "tau") for f in ("alpha", "rho",
                                                                                              "statistics"))
        computed = policy.features.remember(WorldModelHistory(*[getattr(memory, f) for f in (
            "history", "history_valid", "history_actions", "previous", "previous_valid")]))
        for name, part in computed.items():
            for field in ("alpha", "rho", "statistics"):
                assert torch.equal(columns[f"{prefix}{REMEMBERED_PREFIX}{name}.{field}"], getattr(part, field))
    assert columns[f"{REMEMBERED_PREFIX}z.alpha"].shape == (4, H_F)

    batch = learner.table.sample(4, torch.Generator().manual_seed(0))
    computing = {k: v for k, v in batch.items() if REMEMBERED_PREFIX not in k}

    def losses(of):
        torch.manual_seed(7)
        return {k: v.item() for k, v in policy.losses(of)[0].items()}

    assert losses(batch) == losses(computing)
    # The step reads the stored values: other values give another critic loss.
    distrusted = {k: torch.full_like(v, 0.05) if k.endswith("alpha") else v for k, v in batch.items()}
    assert losses(distrusted)["action_critic_loss"] != losses(batch)["action_critic_loss"]
