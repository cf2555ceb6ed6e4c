"""Checkpoints saved before the source moved under ``src/`` (``tests/data/
checkpoints_before_src_layout/``: a ``flow_base``, a ``vtlwm`` and an ``imagine_rl`` over
them, saved by the project at version 0.1.0's flat layout with what each computed for a
fixed input) load through LeRobot's own factory and commands and compute the same."""

import json
import shutil
from pathlib import Path

import pytest
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.policies import get_policy_class, make_pre_post_processors
from safetensors.torch import load_file
from support.console import BIN, run

import lerobot_imagine  # noqa: F401  (registers the policy types, as plugin discovery does)

SAVED = Path(__file__).parent / "data" / "checkpoints_before_src_layout"


@pytest.fixture
def saved(tmp_path) -> Path:
    """A copy, so that nothing a load or an evaluation writes lands in the repository."""
    return Path(shutil.copytree(SAVED, tmp_path / "saved"))


def load(folder: Path):
    config = PreTrainedConfig.from_pretrained(folder)
    policy = get_policy_class(config.type).from_pretrained(folder, config=config).eval()
    return config, policy


def test_every_plugin_type_loads_from_a_checkpoint_of_the_old_layout(saved):
    expected = load_file(str(saved / "expected.safetensors"))
    observation = {k.removeprefix("observation/"): v for k, v in expected.items() if k.startswith("observation/")}

    config, world_model = load(saved / "vtlwm")
    assert config.type == "vtlwm"
    with torch.no_grad():
        states = world_model.encode_observations(
            {k: observation[k].expand(2, 15, -1, -1, -1) for k in observation if "images" in k},
            observation["observation.torque"].expand(2, 15, -1))
        torch.testing.assert_close(states, expected["vtlwm/states"], rtol=0, atol=1e-6)
        rollout = world_model.rollout(states, expected["vtlwm/past_actions"], expected["vtlwm/future_actions"])
        torch.testing.assert_close(rollout, expected["vtlwm/rollout"], rtol=0, atol=1e-6)

    config, base = load(saved / "flow_base")
    assert config.type == "flow_base"
    preprocessor, _ = make_pre_post_processors(config, pretrained_path=str(saved / "flow_base"))
    assert preprocessor.steps  # the saved normalization statistics came back with it

    config, policy = load(saved / "imagine_rl")
    assert config.type == "imagine_rl" and config.action_mode == "mean"
    assert json.loads((saved / "imagine_rl" / "config.json").read_text())["base_policy_path"] == "../flow_base"
    with torch.no_grad():
        chunk = policy.predict_action_chunk(dict(observation))
    torch.testing.assert_close(chunk, expected["imagine_rl/action_chunk"], rtol=0, atol=1e-6)


def test_lerobot_eval_runs_an_imagine_rl_checkpoint_of_the_old_layout(saved, tmp_path):
    out = tmp_path / "eval"
    result = run([str(BIN / "lerobot-eval"), f"--policy.path={saved / 'imagine_rl'}", "--policy.device=cpu",
                  "--env.type=piper", "--env.task=PressButton-v0", "--env.observation_height=32",
                  "--env.observation_width=32", "--env.episode_length=8", "--eval.n_episodes=1",
                  "--eval.batch_size=1", f"--output_dir={out}"], cwd=tmp_path)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    metrics = json.loads((out / "eval_info.json").read_text())["per_task"][0]["metrics"]
    assert len(metrics["successes"]) == 1
