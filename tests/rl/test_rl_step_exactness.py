"""The RL step computes exactly what the straightforward formulation computes: the
confidence-guided cross-attention, the ensemble head, and one step of Algorithm 1 (its four
losses and the gradient of every parameter) against reference code kept here, written
token by token and member by member as the paper states them."""

import math
from contextlib import contextmanager
from types import SimpleNamespace

import pytest
import torch
import torch.nn.functional as F
from support import tiny_parts
from torch.func import functional_call

from lerobot_imagine.dataset_keys import NEXT_PREFIX as NEXT
from lerobot_imagine.policies.imagine_rl import ImagineRLConfig, ImagineRLPolicy
from lerobot_imagine.policies.imagine_rl.attention import ConfidenceGuidedCrossAttention
from lerobot_imagine.policies.imagine_rl.confidence import reliability_statistics
from lerobot_imagine.policies.imagine_rl.configuration_imagine_rl import next_observation_key
from lerobot_imagine.policies.imagine_rl.features import WorldModelHistory
from lerobot_imagine.policies.imagine_rl.modeling_imagine_rl import CANDIDATES
from lerobot_imagine.policies.imagine_rl.networks import BASE_FEATURES, EnsembleHead, FeatureEncoder
from lerobot_imagine.policies.vtlwm import VTLWMConfig, VTLWMPolicy

SIZE, EMBED, TORQUE, H, H_F, ACTIONS, CHUNK, BASE_DIM = 32, 24, 14, 15, 10, 14, 30, 20
#: Tolerances of a rearranged computation, relative to each tensor's own scale: the modules
#: alone run in float64; the policy's step runs in float32 (its encoders read φ(o) as float32).
RELATIVE_FLOAT64, RELATIVE = 1e-10, 1e-5


# ---- reference code: the straightforward formulation ----------------------------------------
def reference_attention(attention: ConfidenceGuidedCrossAttention, query, history, future, history_actions,
                        future_actions, history_valid, future_valid, alpha):
    """Eq. 11 token by token: every token projected to the width, then keys and values."""
    tokens = attention.token(torch.cat([history, future], dim=1))
    tokens = tokens + attention.position + attention.action(torch.cat([history_actions, future_actions], dim=1))
    n, length = tokens.shape[:2]
    heads, head_dim = attention.heads, attention.head_dim
    q = attention.query(query).view(n, heads, 1, head_dim)
    k = attention.key(tokens).view(n, length, heads, head_dim).transpose(1, 2)
    v = attention.value(tokens).view(n, length, heads, head_dim).transpose(1, 2)
    scores = q @ k.transpose(-1, -2) / math.sqrt(head_dim)
    scores = scores + attention.bias(history_valid, future_valid, alpha)[:, None, None, :]
    any_valid = (history_valid.any(-1) | future_valid.any(-1))[:, None, None, None]
    weights = torch.where(any_valid, scores, torch.zeros_like(scores)).softmax(dim=-1)
    weights = torch.where(any_valid, weights, torch.zeros_like(weights))
    context = attention.norm(attention.out((weights @ v).transpose(1, 2).reshape(n, heads * head_dim)))
    return torch.where(any_valid[:, 0, 0], context, torch.zeros_like(context)), weights[:, :, 0]


def reference_head(head: EnsembleHead, x):
    """Eq. 12's heads, every member's first layer on its own copy of x."""
    h = x.unsqueeze(0).expand(head.members, -1, -1)
    for i, layer in enumerate(head.layers):
        h = torch.baddbmm(layer.bias, h, layer.weight)
        if i < len(head.layers) - 1:
            h = F.gelu(F.layer_norm(h, h.shape[-1:]))
    return h.squeeze(-1)


@contextmanager
def sequential_encoders(policy: ImagineRLPolicy):
    """Every FeatureEncoder of ``policy`` runs its LayerNorm, Linear and LayerNorm one after
    the other while the context lasts."""
    encoders = [module for module in policy.modules() if isinstance(module, FeatureEncoder)]
    for encoder in encoders:
        encoder.forward = lambda observation, encoder=encoder: encoder.project(observation[BASE_FEATURES].float())
    try:
        yield
    finally:
        for encoder in encoders:
            del encoder.forward


def reference_tokens(policy: ImagineRLPolicy, memory: WorldModelHistory, chunks, future):
    """Φ_ψ's tokens with all H future slots, the padding after the rollout's H_f included."""
    features = policy.features
    n, slots = memory.history.shape[:2]
    pad = slots - H_F
    future_slots = torch.cat([future, future.new_zeros(n, pad, future.shape[-1])], dim=1)
    future_valid = torch.zeros(n, slots, dtype=torch.bool)
    future_valid[:, :H_F] = True
    history_actions = torch.cat([memory.history_actions, chunks[:, :1]], dim=1)
    aligned = memory.history[:, slots - H_F:]
    available = memory.previous_valid & memory.history_valid[:, slots - H_F:]
    out = {}
    for name, part in (("z", slice(0, EMBED)), ("tau", slice(EMBED, None))):
        alpha, rho = features.confidence(aligned[..., part], memory.previous[..., part], available)
        fill = torch.full((n, pad), features.confidence.alpha_min)
        out[name] = SimpleNamespace(
            history=memory.history[..., part], future=future_slots[..., part], history_actions=history_actions,
            future_actions=chunks[:, :slots], history_valid=memory.history_valid, future_valid=future_valid,
            alpha=torch.cat([alpha, fill], dim=1), rho=torch.cat([rho, torch.full_like(fill, 4.0)], dim=1))
    return out


def reference_q(policy: ImagineRLPolicy, critic, observation, chunks, memory, future):
    """Q_a of every member (members, N), the critic's encoder run for this call."""
    query = critic.query(torch.cat([critic.encoder(observation), chunks.flatten(1)], dim=-1))
    parts = [query]
    if memory is not None:
        tokens = reference_tokens(policy, memory, chunks, future)
        contexts, stats = [], []
        for name, attention in critic.attention.items():
            t = tokens[name]
            contexts.append(reference_attention(attention, query, t.history, t.future, t.history_actions,
                                                t.future_actions, t.history_valid, t.future_valid, t.alpha)[0])
            stats.append(reliability_statistics(t.alpha, t.rho, t.future_valid))
        parts += contexts + stats
    return reference_head(critic.head, torch.cat(parts, dim=-1))


def reference_losses(policy: ImagineRLPolicy, batch):
    """The four losses of one step, every critic evaluation on its own (run it under
    :func:`sequential_encoders`)."""
    observation = {BASE_FEATURES: batch[BASE_FEATURES]}
    following = {BASE_FEATURES: batch[next_observation_key(BASE_FEATURES)]}
    wm = policy.config.use_world_model
    memory = WorldModelHistory.from_batch(batch) if wm else None
    next_memory = WorldModelHistory.from_batch(batch, NEXT) if wm else None
    with torch.no_grad():
        members = reference_q(policy, policy.target_critic, following, batch[CANDIDATES + "next_chunks"],
                              next_memory, batch.get(CANDIDATES + "next_future"))
        td_target = batch["next.reward"] + policy.config.chunk_discount * (1 - batch["next.done"]) * members.mean(0)
    q = reference_q(policy, policy.action_critic, observation, batch["action"], memory,
                    batch.get("wm.executed_future"))
    action_critic_loss = (q - td_target).pow(2).mean()
    with torch.no_grad():
        distillation_target = reference_q(policy, policy.action_critic, observation, batch[CANDIDATES + "fresh_chunks"],
                                          memory, batch.get(CANDIDATES + "fresh_future")).mean(0)
    noise_critic = policy.noise_critic

    def q_noise_of(encoder_params, head_params, latent):
        encoding = functional_call(noise_critic.encoder.project, encoder_params, (observation[BASE_FEATURES],))
        return functional_call(noise_critic.head, head_params, (torch.cat([encoding, latent.flatten(1)], -1),))[:, 0]

    own = lambda module: dict(module.named_parameters())  # noqa: E731
    fresh = batch[CANDIDATES + "fresh_noise"]
    noise_critic_loss = (q_noise_of(own(noise_critic.encoder.project), own(noise_critic.head), fresh)
                         - distillation_target).pow(2).mean()
    latent, log_prob = policy.actor(observation)
    detached = lambda module: {k: v.detach() for k, v in module.named_parameters()}  # noqa: E731
    q_noise = q_noise_of(detached(noise_critic.encoder.project), detached(noise_critic.head), latent)
    actor_loss = (policy.temperature.detach() * log_prob - q_noise).mean()
    target_entropy = policy.config.entropy_target(policy.noise_param.latent_dim)
    temperature_loss = -(policy.log_temperature * (log_prob.detach() + target_entropy)).mean()
    return {"action_critic_loss": action_critic_loss, "noise_critic_loss": noise_critic_loss,
            "actor_loss": actor_loss, "temperature_loss": temperature_loss}, td_target


# ---- what is compared -----------------------------------------------------------------------
def assert_matches(actual, expected, what: str, scale=None, relative=RELATIVE):
    """‖actual − expected‖ within ``relative`` of ‖expected‖ (or of ``scale``, for a tensor
    whose exact value is zero); a missing gradient (None) is zero."""
    actual = torch.zeros_like(expected) if actual is None else actual
    reference = expected.norm() if scale is None else max(expected.norm(), scale)
    error = (actual - expected).norm()
    assert error <= relative * reference, f"{what}: error {error:.3g} against a norm of {reference:.3g}"


def attention_inputs(n=8, slots=H, feature_dim=EMBED, width=64, seed=1):
    g = torch.Generator().manual_seed(seed)
    history_valid = torch.rand(n, slots, generator=g) > 0.3
    history_valid[0] = False  # no valid token at all: a zero context and zero weights
    history_valid[1, :6] = False  # an episode's start
    future_valid = torch.zeros(n, slots, dtype=torch.bool)
    future_valid[:, :H_F] = True
    future_valid[0] = False
    future_valid[2, 4:] = False
    return dict(
        query=torch.randn(n, width, generator=g),
        history=torch.randn(n, slots, feature_dim, generator=g),
        future=torch.randn(n, slots, feature_dim, generator=g),
        history_actions=torch.randn(n, slots, ACTIONS, generator=g),
        future_actions=torch.randn(n, slots, ACTIONS, generator=g),
        history_valid=history_valid, future_valid=future_valid,
        alpha=torch.rand(n, slots, generator=g).clamp(min=0.05),
    )


@pytest.mark.parametrize("future_slots", [H, H_F])
def test_attention_matches_the_token_by_token_formula(future_slots):
    """All H future slots, or only the first H_f (the padding after them left out)."""
    torch.manual_seed(0)
    attention = ConfidenceGuidedCrossAttention(EMBED, ACTIONS, H, width=64, heads=2, head_dim=32).double()
    inputs = {k: v.double() if v.is_floating_point() else v for k, v in attention_inputs().items()}
    expected_context, expected_weights = reference_attention(attention, **inputs)
    given = {**inputs, **{k: inputs[k][:, :future_slots] for k in ("future", "future_actions", "future_valid",
                                                                   "alpha")}}
    context, weights = attention(**given)
    assert weights.shape == expected_weights.shape == (8, 2, 2 * H)
    assert_matches(context, expected_context, "context", relative=RELATIVE_FLOAT64)
    assert_matches(weights, expected_weights, "weights", relative=RELATIVE_FLOAT64)
    assert torch.all(context[0] == 0) and torch.all(weights[0] == 0)
    assert torch.all(weights[1, :, :6] == 0) and torch.all(weights[:, :, H + H_F:] == 0)
    # The same gradients, for a loss that reads the context and the weights.
    probe = torch.randn(2 * H, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    parameters = dict(attention.named_parameters())
    expected = torch.autograd.grad((expected_context.pow(2).sum() + (expected_weights * probe).sum()),
                                   list(parameters.values()))
    actual = torch.autograd.grad((context.pow(2).sum() + (weights * probe).sum()), list(parameters.values()),
                                 allow_unused=True)
    scale = max(g.norm() for g in expected)
    for name, a, e in zip(parameters, actual, expected, strict=True):
        # b_K shifts every score of a (sample, head) alike: its exact gradient is zero.
        assert_matches(a, e, f"grad of {name}", scale if name == "key.bias" else None, RELATIVE_FLOAT64)


def test_ensemble_head_matches_member_by_member():
    torch.manual_seed(0)
    head = EnsembleHead(members=5, inputs=12, hidden=16).double()
    x = torch.randn(9, 12, dtype=torch.float64, requires_grad=True)
    expected, actual = reference_head(head, x), head(x)
    assert actual.shape == (5, 9)
    assert_matches(actual, expected, "Q", relative=RELATIVE_FLOAT64)
    probe = torch.randn(5, 9, dtype=torch.float64)
    wrt = [x, *head.parameters()]
    for a, e in zip(torch.autograd.grad((actual * probe).sum(), wrt), torch.autograd.grad((expected * probe).sum(), wrt),
                    strict=True):
        assert_matches(a, e, "gradient", relative=RELATIVE_FLOAT64)


@pytest.fixture(scope="module")
def world_model():
    torch.manual_seed(1)
    config = tiny_parts.features(VTLWMConfig(device="cpu", push_to_hub=False, image_size=SIZE, patch_size=16,
                                             embed_dim=EMBED, encoder_depth=1, encoder_heads=2, predictor_dim=32,
                                             predictor_depth=1, predictor_heads=2, action_embed_dim=16),
                                 SIZE, torque=True)
    return VTLWMPolicy(config).eval()


def fast_batch(policy: ImagineRLPolicy, n=12, seed=3):
    """A batch as the fast learner's table gives it: φ(o), φ(o'), candidates and world-model
    inputs, with episode starts (invalid history, no earlier rollout) in some rows."""
    g = torch.Generator().manual_seed(seed)
    dx = EMBED + TORQUE
    batch = {BASE_FEATURES: torch.randn(n, BASE_DIM, generator=g),
             next_observation_key(BASE_FEATURES): torch.randn(n, BASE_DIM, generator=g),
             "action": torch.randn(n, CHUNK, ACTIONS, generator=g),
             "next.reward": torch.randn(n, generator=g), "next.done": (torch.arange(n) % 3 == 0).float(),
             CANDIDATES + "fresh_noise": torch.randn(n, *policy.noise_param.latent_shape, generator=g)}
    for name in ("fresh", "next"):
        batch[CANDIDATES + f"{name}_chunks"] = torch.randn(n, CHUNK, ACTIONS, generator=g)
    if policy.config.use_world_model:
        for prefix in ("", NEXT):
            history_valid = torch.ones(n, H, dtype=torch.bool)
            history_valid[0, :7] = False
            history_valid[1, :H - 1] = False
            previous_valid = torch.ones(n, H_F, dtype=torch.bool)
            previous_valid[:2] = False
            previous_valid[3, :4] = False
            batch.update({f"{prefix}wm.history": torch.randn(n, H, dx, generator=g),
                          f"{prefix}wm.history_valid": history_valid,
                          f"{prefix}wm.history_actions": torch.randn(n, H - 1, ACTIONS, generator=g),
                          f"{prefix}wm.previous": torch.randn(n, H_F, dx, generator=g),
                          f"{prefix}wm.previous_valid": previous_valid})
        batch["wm.executed_future"] = torch.randn(n, H_F, dx, generator=g)
        for name in ("fresh", "next"):
            batch[CANDIDATES + f"{name}_future"] = torch.randn(n, H_F, dx, generator=g)
    return batch


@pytest.mark.parametrize("use_world_model", [True, False], ids=["imagine_rl", "dsrl"])
def test_one_step_matches_the_reference_losses_and_gradients(world_model, use_world_model):
    torch.manual_seed(2)
    config = tiny_parts.features(ImagineRLConfig(
        device="cpu", push_to_hub=False, image_size=SIZE, use_world_model=use_world_model,
        world_model_embed_dim=EMBED, observation_encoder="base_features", base_feature_dim=BASE_DIM,
        num_critics=4, feature_dim=32, attention_width=64, attention_heads=2, attention_head_dim=32, head_hidden=48,
        noise_parameterization="steered_subspace", noise_modes=2), SIZE)
    policy = ImagineRLPolicy(config, world_model=world_model if use_world_model else None)
    with torch.no_grad():  # parameters away from their initial values (LayerNorms too), as after some steps
        for p in policy.parameters():
            p.add_(0.1 * torch.randn_like(p))
    batch = fast_batch(policy)
    parameters = {n: p for n, p in policy.named_parameters() if p.requires_grad}

    torch.manual_seed(7)
    with sequential_encoders(policy):
        expected, expected_target = reference_losses(policy, batch)
        expected_grads = torch.autograd.grad(sum(expected.values()), list(parameters.values()), allow_unused=True)
    torch.manual_seed(7)
    actual, logs = policy.losses(batch)
    actual_grads = torch.autograd.grad(sum(actual.values()), list(parameters.values()), allow_unused=True)

    assert actual.keys() == expected.keys()
    for name in expected:
        assert_matches(actual[name], expected[name], name)
    assert logs["q_target_mean"] == pytest.approx(expected_target.mean().item(), rel=RELATIVE, abs=1e-6)
    assert_matches(policy.td_target(batch, batch[CANDIDATES + "next_chunks"], batch.get(CANDIDATES + "next_future"))[0],
                   expected_target, "td_target")
    scale = max(g.norm() for g in expected_grads if g is not None)
    for name, a, e in zip(parameters, actual_grads, expected_grads, strict=True):
        if e is None:
            assert a is None, f"{name} gets a gradient the reference does not give it"
            continue
        # Every attention's b_K shifts all scores of a (sample, head) alike: its exact gradient is zero.
        assert_matches(a, e, f"grad of {name}", scale if name.endswith("key.bias") else None)
    with torch.no_grad(), sequential_encoders(policy):
        memory = WorldModelHistory.from_batch(batch) if use_world_model else None
        executed = reference_q(policy, policy.action_critic, {BASE_FEATURES: batch[BASE_FEATURES]}, batch["action"],
                               memory, batch.get("wm.executed_future")).mean(0)
    assert_matches(policy.executed_chunk_value(batch), executed, "executed_chunk_value")
