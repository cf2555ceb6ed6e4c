"""LeRobot finds the plugin by itself, through its real console scripts.

LeRobot only *logs* an exception raised while importing a plugin, so a broken import
would silently remove our types; these tests run fresh interpreters and the real
commands, and fail when a type is missing.
"""

import json
import sys
from pathlib import Path

from support.console import BIN, run


def test_lerobot_plugin_discovery_registers_our_types(tmp_path):
    code = (
        "import logging, sys\n"
        "logging.basicConfig(level=logging.ERROR)\n"
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "register_third_party_plugins()\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "from lerobot.robots import RobotConfig\n"
        "from lerobot.teleoperators import TeleoperatorConfig\n"
        "from lerobot.configs import PreTrainedConfig\n"
        "assert 'lerobot_imagine' in sys.modules, 'plugin module not imported'\n"
        "print(sorted(EnvConfig.get_known_choices()))\n"
        "print(sorted(RobotConfig.get_known_choices()))\n"
        "print(sorted(TeleoperatorConfig.get_known_choices()))\n"
        "print(sorted(PreTrainedConfig.get_known_choices()))\n"
    )
    result = run([sys.executable, "-c", code], cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "Could not import third-party plugin" not in result.stderr, result.stderr
    envs, robots, teleops, policies = result.stdout.strip().splitlines()[-4:]
    assert "'piper'" in envs
    assert "'piper_sim'" in robots
    assert "'piper_expert'" in teleops and "'piper_keyboard'" in teleops
    assert all(f"'{policy}'" in policies for policy in ("flow_base", "imagine_rl", "vtlwm"))


def test_lerobot_eval_runs_a_lerobot_policy_in_the_piper_sim(tmp_path):
    out = tmp_path / "eval"
    result = run(
        [
            str(BIN / "lerobot-eval"),
            "--env.type=piper",
            "--env.task=PressButton-v0",
            "--env.episode_length=8",
            "--policy.type=act",
            "--policy.pretrained_backbone_weights=null",
            "--policy.device=cpu",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            f"--output_dir={out}",
        ],
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    info = json.loads((out / "eval_info.json").read_text())
    metrics = info["per_task"][0]["metrics"]
    assert len(metrics["successes"]) == 2
    assert all(Path(p).exists() for p in metrics["video_paths"])
