"""The Imagine-RL data path end to end: collect into the replay buffer, prepare the
world-model inputs once, train with ``lerobot-train --policy.type=imagine_rl`` (and the
DSRL switch) in a subprocess."""

import gymnasium as gym
import pytest
import torch
from safetensors.torch import load_file
from tiny_parts import CAMERAS, features, save_tiny_flow_base

import lerobot_imagine.envs  # noqa: F401  (registers piper/*)
from lerobot_imagine.base_policies import load_frozen_base, make_noise_parameterization
from lerobot_imagine.policies.imagine_rl import ImagineRLConfig, ImagineRLPolicy
from lerobot_imagine.policies.vtlwm import VTLWMConfig, VTLWMPolicy
from lerobot_imagine.rl import collect_episode
from lerobot_imagine.rl.buffer import ReplayBuffer
from console import BIN, run


@pytest.fixture(scope="module")
def buffer(tmp_path_factory):
    work = tmp_path_factory.mktemp("rl")
    save_tiny_flow_base(work / "base")
    wm_config = features(VTLWMConfig(device="cpu", push_to_hub=False, image_size=32, patch_size=16, embed_dim=32,
                                     encoder_depth=1, encoder_heads=2, predictor_dim=32, predictor_depth=1,
                                     predictor_heads=2, action_embed_dim=16), torque=True)
    VTLWMPolicy(wm_config).save_pretrained(work / "wm")

    base = load_frozen_base(work / "base", device="cpu")
    noise = make_noise_parameterization("full_chunk", 30, 14)
    env = gym.make("piper/PressButton-v0", observation_height=32, observation_width=32, max_episode_steps=25)
    replay = ReplayBuffer.open(work / "buffer", list(CAMERAS), (32, 32, 3), noise.latent_shape, (30, 14))
    for seed in range(3):
        episode = collect_episode(env, base, noise, lambda b, draws: torch.randn(1, *noise.latent_shape), seed=seed)
        replay.add(episode, seed, env.unwrapped.task_description)
    replay.close()
    prepared = run([str(BIN / "lerobot-imagine"), "prepare-buffer", f"--buffer={work / 'buffer'}",
                    f"--world_model_path={work / 'wm'}"], cwd=work)
    assert prepared.returncode == 0, prepared.stdout[-3000:] + prepared.stderr[-3000:]
    return work


def test_prepared_inputs_cover_every_transition(buffer):
    table = load_file(str(buffer / "buffer" / "world_model_inputs.safetensors"))
    assert table["index"].tolist() == list(range(9))
    assert table["wm.history"].shape == (9, 15, 32 + 14)
    assert table["wm.executed_future"].shape == (9, 10, 46)
    assert table["next.wm.history"].shape == (9, 15, 46)
    # Queries start at frames 0, 10, 20 of each 26-frame episode: the first has one valid frame.
    assert table["wm.history_valid"][0].sum() == 1 and table["wm.history_valid"][1].sum() == 11
    assert not table["wm.previous_valid"][0].any() and table["wm.previous_valid"][1].all()


@pytest.mark.parametrize("use_world_model", ["true", "false"])
def test_lerobot_train_runs_imagine_rl_and_dsrl_on_the_buffer(buffer, use_world_model):
    out = buffer / f"train_{use_world_model}"
    result = run([str(BIN / "lerobot-train"), "--policy.type=imagine_rl", "--policy.device=cpu",
                  "--policy.push_to_hub=false", f"--policy.base_policy_path={buffer / 'base'}",
                  f"--policy.world_model_path={buffer / 'wm'}", "--policy.world_model_embed_dim=32",
                  f"--policy.world_model_inputs_path={buffer / 'buffer' / 'world_model_inputs.safetensors'}",
                  f"--policy.use_world_model={use_world_model}", "--policy.num_critics=2",
                  "--dataset.repo_id=local/buffer_transitions", f"--dataset.root={buffer / 'buffer' / 'transitions'}",
                  "--steps=3", "--batch_size=4", "--num_workers=0", "--log_freq=1", "--save_freq=3",
                  "--wandb.enable=false", f"--output_dir={out}"], cwd=buffer)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    log = result.stdout + result.stderr
    assert "action_critic_loss" in log and "q_action_mean" in log
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    assert (checkpoint / "model.safetensors").is_file()


def test_inputs_of_another_horizon_than_the_critic_reads_are_refused_naming_both(buffer):
    inputs = buffer / "buffer" / "world_model_inputs.safetensors"
    config = features(ImagineRLConfig(device="cpu", use_world_model=True, world_model_embed_dim=32,
                                      world_model_horizon=5, world_model_inputs_path=str(inputs)), torque=True)
    policy = ImagineRLPolicy(config, base=load_frozen_base(buffer / "base", device="cpu"))
    with pytest.raises(ValueError, match=r"made with the world model's H_f = 10; this critic reads H_f = 5"):
        policy._with_world_model_inputs({"index": torch.tensor([0, 1])})
    world_model = VTLWMPolicy.from_pretrained(buffer / "wm")
    with pytest.raises(ValueError, match=r"\(32, 14, 15, 10\); this policy was configured for \(32, 14, 15, 5\)"):
        policy.attach_world_model(world_model)
