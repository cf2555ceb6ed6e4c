"""The imagine_rl policy: one step of Algorithm 1, gradient isolation, the DSRL switch,
save/load, and a toy problem only a world-model critic can solve."""

import json

import pytest
import torch
from lerobot.processor import make_default_pre_post_processors
from support import tiny_parts

from lerobot_imagine.frozen_bases import FlowBaseNoisePolicy
from lerobot_imagine.policies.flow_base import FlowBaseConfig, FlowBasePolicy
from lerobot_imagine.policies.imagine_rl import ImagineRLConfig, ImagineRLPolicy
from lerobot_imagine.policies.imagine_rl.configuration_imagine_rl import next_observation_key
from lerobot_imagine.policies.vtlwm import VTLWMConfig, VTLWMPolicy

CAMERAS = [f"observation.images.{c}" for c in ("left_wrist", "right_wrist", "top")]
SIZE, EMBED, TORQUE, H, H_F = 32, 32, 14, 15, 10


def features(config, torque=False):
    return tiny_parts.features(config, SIZE, torque)


@pytest.fixture(scope="module")
def base():
    torch.manual_seed(0)
    config = features(FlowBaseConfig(device="cpu", push_to_hub=False, image_size=SIZE))
    return FlowBaseNoisePolicy(FlowBasePolicy(config), *make_default_pre_post_processors(config, None))


@pytest.fixture(scope="module")
def world_model():
    torch.manual_seed(1)
    config = features(VTLWMConfig(device="cpu", push_to_hub=False, image_size=SIZE, patch_size=16, embed_dim=EMBED,
                                  encoder_depth=1, encoder_heads=2, predictor_dim=32, predictor_depth=1,
                                  predictor_heads=2, action_embed_dim=16), torque=True)
    return VTLWMPolicy(config).eval()


def make_policy(base, world_model, use_world_model=True, **kwargs):
    torch.manual_seed(2)
    config = features(ImagineRLConfig(device="cpu", push_to_hub=False, use_world_model=use_world_model,
                                      image_size=SIZE, world_model_embed_dim=EMBED, **kwargs))
    return ImagineRLPolicy(config, base=base, world_model=world_model if use_world_model else None)


def memory(batch_size, generator, prefix=""):
    dx = EMBED + TORQUE
    valid = torch.ones(batch_size, H, dtype=torch.bool)
    valid[0, :5] = False  # an episode start
    previous_valid = torch.ones(batch_size, H_F, dtype=torch.bool)
    previous_valid[0] = False
    return {
        f"{prefix}wm.history": torch.randn(batch_size, H, dx, generator=generator),
        f"{prefix}wm.history_valid": valid,
        f"{prefix}wm.history_actions": torch.randn(batch_size, H - 1, 14, generator=generator),
        f"{prefix}wm.previous": torch.randn(batch_size, H_F, dx, generator=generator),
        f"{prefix}wm.previous_valid": previous_valid,
    }


def transition_batch(batch_size=4, with_world_model=True, seed=3):
    g = torch.Generator().manual_seed(seed)
    batch = {}
    for key, prefix in ((lambda k: k, ""), (next_observation_key, "next.")):
        for cam in CAMERAS:
            batch[key(cam)] = torch.rand(batch_size, 3, SIZE, SIZE, generator=g)
        batch[key("observation.state")] = torch.randn(batch_size, 14, generator=g)
        if with_world_model:
            batch.update(memory(batch_size, g, prefix))
    batch["action"] = torch.randn(batch_size, 30, 14, generator=g)
    batch["next.reward"] = torch.tensor([-1.0, 5.0, -50.0, -1.0][:batch_size])
    batch["next.done"] = torch.tensor([0.0, 1.0, 1.0, 0.0][:batch_size])
    return batch


def test_forward_returns_one_loss_and_logs_every_part(base, world_model):
    policy = make_policy(base, world_model)
    loss, logs = policy.forward(transition_batch())
    assert loss.dim() == 0 and torch.isfinite(loss)
    for key in ("action_critic_loss", "noise_critic_loss", "actor_loss", "temperature_loss", "q_action_mean",
                "q_target_mean", "q_noise_mean", "temperature"):
        assert key in logs
    assert policy.config.chunk_discount == pytest.approx(0.997 ** 10)


PARTS = {
    "action_critic_loss": ("action_critic.",),
    "noise_critic_loss": ("noise_critic.",),
    "actor_loss": ("actor.",),
    "temperature_loss": ("log_temperature",),
}


@pytest.mark.parametrize("use_world_model", [True, False])
def test_each_loss_moves_only_its_own_parameters(base, world_model, use_world_model):
    policy = make_policy(base, world_model, use_world_model)
    losses, _ = policy.losses(transition_batch(with_world_model=use_world_model))
    assert not any(p.requires_grad for p in policy.target_critic.parameters())  # targets never get gradients
    named = {n: p for n, p in policy.named_parameters() if p.requires_grad}
    for loss_name, owners in PARTS.items():
        grads = torch.autograd.grad(losses[loss_name], list(named.values()), retain_graph=True, allow_unused=True)
        for (name, _), grad in zip(named.items(), grads, strict=True):
            touched = grad is not None and grad.abs().sum() > 0
            if name.startswith(owners):
                continue
            assert not touched, f"{loss_name} moves {name}"
        own = [g for (n, _), g in zip(named.items(), grads, strict=True) if n.startswith(owners) and g is not None]
        assert own and any(g.abs().sum() > 0 for g in own), f"{loss_name} moves none of its own parameters"
    # Frozen collaborators are outside the module tree and never trained.
    assert not any(p.requires_grad for p in base.policy.parameters())
    assert not any(p.requires_grad for p in world_model.parameters())


def test_td_target_is_the_mean_of_the_ensemble_targets(base, world_model):
    policy = make_policy(base, world_model)
    batch = transition_batch()
    torch.manual_seed(5)
    target, members = policy.td_target(batch)
    assert members.shape == (10, 4)
    expected = batch["next.reward"] + 0.997 ** 10 * (1 - batch["next.done"]) * members.mean(0)
    torch.testing.assert_close(target, expected)
    assert not torch.allclose(members.mean(0), members.min(0).values)
    torch.testing.assert_close(target[1:3], batch["next.reward"][1:3])  # absorbing: no bootstrap


def test_dsrl_switch_removes_every_world_model_input(base, world_model):
    dsrl = make_policy(base, world_model, use_world_model=False)
    assert len(dsrl.action_critic.attention) == 0 and "features" not in dsrl._frozen
    assert not any("attention" in n for n, _ in dsrl.named_parameters())
    loss, _ = dsrl.forward(transition_batch(with_world_model=False))  # no wm.* keys at all
    assert torch.isfinite(loss)
    full = make_policy(base, world_model)
    with pytest.raises(KeyError, match="wm.history"):
        full.forward(transition_batch(with_world_model=False))
    # Same base, same networks apart from the world-model fusion.
    shared = {n for n, _ in dsrl.named_parameters()}
    assert shared <= {n for n, _ in full.named_parameters()}


def test_target_update_is_polyak(base, world_model):
    policy = make_policy(base, world_model)
    with torch.no_grad():
        for p in policy.action_critic.parameters():
            p.add_(1.0)
    before = [p.clone() for p in policy.target_critic.parameters()]
    policy.update()
    for old, new, source in zip(before, policy.target_critic.parameters(), policy.action_critic.parameters(), strict=True):
        torch.testing.assert_close(new, old + 0.005 * (source - old))


def test_optimizer_groups_carry_the_papers_learning_rates(base, world_model):
    policy = make_policy(base, world_model)
    groups = policy.get_optim_params()
    assert [g["lr"] for g in groups] == [5e-5, 1e-4, 3e-4]
    ids = [id(p) for g in groups for p in g["params"]]
    trainable = [p for n, p in policy.named_parameters() if not n.startswith("target_critic.")]
    assert len(ids) == len(set(ids)) == len(trainable)
    assert all(p.requires_grad for p in trainable)


def test_save_load_round_trip(base, world_model, tmp_path):
    policy = make_policy(base, world_model).eval()
    policy.save_pretrained(tmp_path)
    loaded = ImagineRLPolicy.from_pretrained(tmp_path, base=base, world_model=world_model).eval()
    for (name, a), (_, b) in zip(policy.state_dict().items(), loaded.state_dict().items(), strict=True):
        torch.testing.assert_close(a, b, msg=name)
    batch = transition_batch()
    torch.testing.assert_close(policy.predict_action_chunk(batch, deterministic=True),
                               loaded.predict_action_chunk(batch, deterministic=True))
    assert loaded.config.use_world_model and loaded.config.num_critics == 10
    assert loaded.config.base_feature_dim == base.feature_dim


def test_action_modes_mean_sample_and_best_of_k(base, world_model):
    obs = {k: v for k, v in transition_batch().items() if k.startswith("observation.") and ".next." not in k}
    mean = make_policy(base, world_model, action_mode="mean").eval()
    torch.testing.assert_close(mean.predict_action_chunk(obs), mean.predict_action_chunk(obs))
    sampled = make_policy(base, world_model).eval()  # the default: w ~ π_θ(·|o), as DSRL evaluates
    assert sampled.config.action_mode == "sample"
    assert not torch.allclose(sampled.predict_action_chunk(obs), sampled.predict_action_chunk(obs))
    for source in ("actor", "base"):
        picker = make_policy(base, world_model, use_world_model=False, action_mode="best_of_k", best_of_k=6,
                             best_of_k_source=source).eval()
        torch.manual_seed(11)
        chosen = picker.predict_action_chunk(obs)
        torch.manual_seed(11)
        observation = picker._observation(obs)
        if source == "base":
            latents = torch.randn(4, 6, *picker.noise_param.latent_shape)
        else:
            latents = picker.actor({k: v.repeat_interleave(6, 0) for k, v in observation.items()})[0].unflatten(0, (4, 6))
        candidates = picker.decode(obs, latents)
        values = torch.stack([picker.executed_chunk_value({**obs, "action": candidates[:, k]}) for k in range(6)], 1)
        torch.testing.assert_close(chosen, candidates[torch.arange(4), values.argmax(1)])
    with pytest.raises(ValueError, match="action_mode must be one of"):
        make_policy(base, world_model, action_mode="greedy")


def test_select_action_executes_the_first_h_q_actions_of_the_decoded_chunk(base, world_model):
    policy = make_policy(base, world_model, action_mode="mean").eval()
    obs = {k: v[:1] for k, v in transition_batch().items() if k.startswith("observation.")}
    chunk = policy.predict_action_chunk(obs)
    actions = [policy.select_action(obs) for _ in range(10)]
    torch.testing.assert_close(torch.stack(actions, 1), chunk[:, :10])
    assert len(policy._action_queue) == 0


def test_toy_problem_only_the_world_model_critic_can_solve(base, world_model):
    """Two transitions look identical now (same image, state and chunk) and differ only in
    the past that the world model turns into different futures: one succeeds, one fails."""
    batch = transition_batch(batch_size=2, seed=7)
    for key, value in batch.items():
        if not key.startswith(("wm.", "next.wm.", "next.reward", "next.done")):
            batch[key] = value[:1].expand_as(value).clone()
    batch["next.reward"], batch["next.done"] = torch.tensor([5.0, -50.0]), torch.ones(2)
    for key in ("wm.history_valid", "wm.previous_valid"):
        batch[key] = torch.ones_like(batch[key])
    results = {}
    for use_world_model in (True, False):
        policy = make_policy(base, world_model, use_world_model)
        optimizer = torch.optim.Adam(policy.action_critic.parameters(), lr=1e-3)
        observation = policy._observation(batch)
        td_target, _ = policy.td_target(batch)  # terminal: the rewards themselves
        for _ in range(200):
            q = policy.q_values(policy.action_critic, observation, batch["action"], policy._memory(batch))
            loss = (q - td_target).pow(2).mean()  # the action-critic loss of Eq. 3
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        with torch.no_grad():
            results[use_world_model] = policy.q_values(policy.action_critic, observation, batch["action"],
                                                       policy._memory(batch)).mean(0)
    imagine, dsrl = results[True], results[False]
    assert imagine[0] > 0 > -20 > imagine[1]  # ranks success above failure (targets 5 and −50)
    torch.testing.assert_close(dsrl[0], dsrl[1])  # cannot tell them apart


def test_a_stored_executed_future_gives_the_same_q_without_a_rollout(base, world_model):
    policy = make_policy(base, world_model)
    batch = transition_batch()
    memory = policy._memory(batch)
    observation = policy._observation(batch)
    imagined = policy.features.imagine(memory, batch["action"])
    assert imagined.shape == (4, H_F, EMBED + TORQUE)
    rolled = policy.q_values(policy.action_critic, observation, batch["action"], memory)
    stored = policy.q_values(policy.action_critic, observation, batch["action"], memory, imagined)
    torch.testing.assert_close(rolled, stored)
    torch.manual_seed(9)
    without, _ = policy.losses(batch)
    torch.manual_seed(9)
    with_stored, _ = policy.losses({**batch, "wm.executed_future": imagined})
    torch.testing.assert_close(without["action_critic_loss"], with_stored["action_critic_loss"])


def test_world_model_inputs_are_cut_from_per_frame_latents(world_model):
    from lerobot_imagine.policies.imagine_rl.features import WorldModelHistory
    from lerobot_imagine.policies.imagine_rl.world_model_inputs import world_model_inputs

    g = torch.Generator().manual_seed(0)
    lengths = [40, 30]  # two episodes in dataset order
    latents = torch.randn(sum(lengths), EMBED + TORQUE, generator=g)
    actions = torch.randn(sum(lengths), 14, generator=g)
    frame_index = torch.cat([torch.arange(n) for n in lengths])
    rows = torch.tensor([25, 3, 40 + 12])  # mid-episode, near the start, second episode
    chunks = torch.randn(3, 30, 14, generator=g)
    inputs = world_model_inputs(world_model, latents, actions, frame_index, rows, H_F, chunks)
    memory = WorldModelHistory.from_batch(inputs)

    torch.testing.assert_close(memory.history[0], latents[11:26])
    assert memory.history_valid[0].all() and memory.history_valid[1].sum() == 4
    torch.testing.assert_close(memory.history[1, -4:], latents[0:4])
    torch.testing.assert_close(memory.history[1, 0], latents[0])  # padded with the episode's first frame
    torch.testing.assert_close(memory.history_actions[0], actions[11:25])
    torch.testing.assert_close(memory.history[2, -13:], latents[40:53])  # never crosses into episode one
    # P^prev: the rollout made at t − H_f under the actions executed since.
    expected = world_model.rollout(latents[1:16][None], actions[1:15][None], actions[15:25][None])
    torch.testing.assert_close(memory.previous[0], expected[0])
    assert memory.previous_valid.tolist() == [[True] * H_F, [False] * H_F, [True] * H_F]
    torch.testing.assert_close(memory.executed_future[0], world_model.rollout(
        latents[11:26][None], actions[11:25][None], chunks[:1, :H_F])[0])


def test_a_moved_checkpoint_finds_its_base_and_acts_without_loading_the_world_model(base, world_model, tmp_path):
    import shutil

    home = tmp_path / "home"
    base.policy.save_pretrained(home / "base")
    for processor in (base.preprocessor, base.postprocessor):
        processor.save_pretrained(home / "base")
    world_model.save_pretrained(home / "world_model")
    policy = make_policy(base, world_model, action_mode="mean").eval()
    policy.config.base_policy_path, policy.config.world_model_path = str(home / "base"), str(home / "world_model")
    policy.config.world_model_inputs_path = str(home / "buffer" / "world_model_inputs.safetensors")
    policy.save_pretrained(home / "run" / "pretrained_model")
    saved = json.loads((home / "run" / "pretrained_model" / "config.json").read_text())
    assert saved["base_policy_path"] == "../../base" and saved["world_model_path"] == "../../world_model"
    assert saved["world_model_inputs_path"] is None  # training data, not part of the policy
    assert policy.config.base_policy_path == str(home / "base")  # the live config is untouched

    moved = tmp_path / "elsewhere"
    shutil.move(home, moved)
    loaded = ImagineRLPolicy.from_pretrained(moved / "run" / "pretrained_model").eval()
    assert loaded.config.base_policy_path == str((moved / "base").resolve())
    obs = {k: v for k, v in transition_batch().items() if k.startswith("observation.") and ".next." not in k}
    torch.testing.assert_close(loaded.predict_action_chunk(obs), policy.predict_action_chunk(obs))
    assert "features" not in loaded._frozen  # acting never loads the world model
    assert loaded.features.world_model.config.embed_dim == EMBED  # training loads it on first use


def test_acting_history_cuts_the_same_inputs_as_the_buffer_from_the_running_episodes(world_model):
    from lerobot_imagine.dataset_keys import OBS_TORQUE
    from lerobot_imagine.policies.imagine_rl.acting_history import ActingHistory
    from lerobot_imagine.policies.imagine_rl.world_model_inputs import world_model_inputs

    g = torch.Generator().manual_seed(4)
    envs, frames, k = 2, 13, 3
    observations = [{**{cam: torch.rand(envs, 3, SIZE, SIZE, generator=g) for cam in world_model.cameras},
                     OBS_TORQUE: torch.randn(envs, 14, generator=g)} for _ in range(frames)]
    actions = torch.randn(frames - 1, envs, 14, generator=g)
    history = ActingHistory(world_model, H_F)
    for t, observation in enumerate(observations):
        history.observe(observation)
        if t < frames - 1:
            history.executed(actions[t])
    chunks = torch.randn(envs, k, 30, 14, generator=g)
    got = history.inputs(chunks)

    # The buffer's way: both episodes in dataset order, the query at each one's last frame.
    latents = torch.cat([world_model.encode_observations({cam: torch.stack([o[cam][i] for o in observations])
                                                          for cam in world_model.cameras},
                                                         torch.stack([o[OBS_TORQUE][i] for o in observations]))
                         for i in range(envs)])
    executed = torch.cat([torch.cat([actions[:, i], torch.zeros(1, 14)]) for i in range(envs)])
    rows = torch.tensor([frames - 1, 2 * frames - 1]).repeat_interleave(k)
    expected = world_model_inputs(world_model, latents, executed, torch.arange(frames).repeat(envs), rows, H_F,
                                  chunks.flatten(0, 1))
    assert sorted(got) == sorted(expected)
    for key in expected:
        torch.testing.assert_close(got[key], expected[key], msg=key)
    assert got["wm.history_valid"][0].sum() == frames and got["wm.previous_valid"].all()
    history.reset()
    with pytest.raises(RuntimeError, match="observe\\(\\) the current frame first"):
        history.inputs(chunks)
    with pytest.raises(KeyError, match="observation.torque"):
        history.observe({cam: observations[0][cam] for cam in world_model.cameras})


def test_best_of_k_with_the_world_model_critic_ranks_on_the_running_episodes_frames(base, world_model):
    from lerobot_imagine.dataset_keys import OBS_TORQUE
    from lerobot_imagine.policies.imagine_rl.features import WorldModelHistory
    from lerobot_imagine.policies.imagine_rl.world_model_inputs import world_model_inputs

    policy = make_policy(base, world_model, action_mode="best_of_k", best_of_k=4).eval()
    g = torch.Generator().manual_seed(5)
    cameras = sorted({*policy.config.cameras, *world_model.cameras})
    frames = [{**{cam: torch.rand(2, 3, SIZE, SIZE, generator=g) for cam in cameras},
               "observation.state": torch.randn(2, 14, generator=g), OBS_TORQUE: torch.randn(2, 14, generator=g)}
              for _ in range(11)]
    policy.reset()
    executed = [policy.select_action(frame) for frame in frames[:10]]  # the first query ranks on one frame
    torch.manual_seed(3)
    chosen = policy.select_action(frames[10])  # the second query: 11 frames, 10 actions
    # The same K candidates again, ranked by the critic on inputs cut from those frames.
    torch.manual_seed(3)
    observation = policy._observation(frames[10])
    latents = policy.actor({k: v.repeat_interleave(4, 0) for k, v in observation.items()})[0].unflatten(0, (2, 4))
    candidates = policy.decode(frames[10], latents)
    latents_seen = torch.cat([world_model.encode_observations({cam: torch.stack([f[cam][i] for f in frames])
                                                               for cam in world_model.cameras},
                                                              torch.stack([f[OBS_TORQUE][i] for f in frames]))
                              for i in range(2)])
    actions = torch.cat([torch.cat([torch.stack([a[i] for a in executed]), torch.zeros(1, 14)]) for i in range(2)])
    inputs = world_model_inputs(world_model, latents_seen, actions, torch.arange(11).repeat(2),
                                torch.tensor([10, 21]).repeat_interleave(4), H_F, candidates.flatten(0, 1))
    values = policy.q_values(policy.action_critic, {k: v.repeat_interleave(4, 0) for k, v in observation.items()},
                             candidates.flatten(0, 1), WorldModelHistory.from_batch(inputs),
                             inputs["wm.executed_future"]).mean(0).view(2, 4)
    torch.testing.assert_close(chosen, candidates[torch.arange(2), values.argmax(1), 0])
    assert policy.acting_history.frames == 11 and len(policy.acting_history.actions) == 11
    policy.reset()
    assert policy.acting_history.frames == 0


def test_the_prior_term_is_the_kl_to_the_bases_noise_and_moves_only_the_actor(base, world_model):
    batch = transition_batch(with_world_model=False)
    plain = make_policy(base, world_model, False)
    regularized = make_policy(base, world_model, False, prior_weight=0.5)  # the same weights
    torch.manual_seed(3)
    without, logs = plain.losses(batch)
    torch.manual_seed(3)
    with_prior, logs_prior = regularized.losses(batch)
    assert logs["prior_kl"] == pytest.approx(logs_prior["prior_kl"])
    assert float(with_prior["actor_loss"] - without["actor_loss"]) == pytest.approx(0.5 * logs["prior_kl"], rel=1e-4)
    for name in ("action_critic_loss", "noise_critic_loss", "temperature_loss"):
        torch.testing.assert_close(with_prior[name], without[name])
    named = {n: p for n, p in regularized.named_parameters() if p.requires_grad}
    grads = torch.autograd.grad(with_prior["actor_loss"], list(named.values()), allow_unused=True)
    moved = {n for (n, _), g in zip(named.items(), grads, strict=True) if g is not None and g.abs().sum() > 0}
    assert moved and all(n.startswith("actor.") for n in moved)
    # One sample of log π(w|o) − log N(w; 0, I): for the density of N(0, I) itself it is zero.
    from lerobot_imagine.policies.imagine_rl.modeling_imagine_rl import standard_normal_log_density

    w = torch.randn(5, 2, 14)
    expected = torch.distributions.Normal(0.0, 1.0).log_prob(w).flatten(1).sum(1)
    torch.testing.assert_close(standard_normal_log_density(w), expected)
    with pytest.raises(ValueError, match="prior_weight must not be negative"):
        make_policy(base, world_model, False, prior_weight=-1.0)
