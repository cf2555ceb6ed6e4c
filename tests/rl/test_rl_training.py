"""The Imagine-RL data path end to end: collect into the replay buffer, prepare the
world-model inputs once, train with ``lerobot-train --policy.type=imagine_rl`` (and the
DSRL switch) in a subprocess."""

import pytest
import torch
from safetensors.torch import load_file
from support.console import BIN, run
from support.tiny_parts import features

import lerobot_imagine.envs  # noqa: F401  (registers piper/*)
from lerobot_imagine.frozen_bases import load_frozen_base
from lerobot_imagine.policies.imagine_rl import ImagineRLConfig, ImagineRLPolicy
from lerobot_imagine.policies.vtlwm import VTLWMPolicy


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


def test_the_policy_reads_each_rows_confidence_computed_once_from_the_prepared_file(buffer):
    """The prepared file holds the world model's outputs only; the policy adds each row's α, ρ
    and g^m once, when it loads the file, and its rows carry exactly what ``remember`` makes."""
    from lerobot_imagine.dataset_keys import NEXT_PREFIX
    from lerobot_imagine.policies.imagine_rl.features import REMEMBERED_PREFIX, WorldModelHistory

    inputs = buffer / "buffer" / "world_model_inputs.safetensors"
    assert not any(REMEMBERED_PREFIX in key for key in load_file(str(inputs)))
    config = features(ImagineRLConfig(device="cpu", use_world_model=True, world_model_embed_dim=32,
                                      world_model_path=str(buffer / "wm"), world_model_inputs_path=str(inputs)),
                      torque=True)
    policy = ImagineRLPolicy(config, base=load_frozen_base(buffer / "base", device="cpu"))
    rows = policy._with_world_model_inputs({"index": torch.tensor([4, 0, 7])})
    for prefix in ("", NEXT_PREFIX):
        memory = WorldModelHistory.from_batch(rows, prefix)
        fresh = WorldModelHistory(memory.history, memory.history_valid, memory.history_actions, memory.previous,
                                  memory.previous_valid)
        for name, computed in policy.features.remember(fresh).items():
            for field in ("alpha", "rho", "statistics"):
                assert torch.equal(memory.remembered[f"{name}.{field}"], getattr(computed, field)), (prefix, name)
    assert not rows["wm.previous_valid"][1].any()  # transition 0 starts its episode: no earlier window
    assert torch.all(rows[f"{REMEMBERED_PREFIX}z.alpha"][1] == policy.config.confidence_alpha_min)
