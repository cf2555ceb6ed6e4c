"""Mistyped options of the recording commands and the sim's LeRobot env, tried through the
console scripts as a new user would: each is refused before anything is written, with a
message that names the value and what was expected, and the corrected command then runs."""

import json

import pytest
from support.console import BIN, run
from support.tiny_parts import save_tiny_flow_base


def record(root, *options):
    return run([str(BIN / "lerobot-imagine"), "record", "--robot.image_height=32", "--robot.image_width=32",
                "--dataset.repo_id=local/piper", f"--dataset.root={root}", "--dataset.video=false", *options])


@pytest.mark.parametrize("options, message", [
    (["--robot.task=PressButon"], "Unknown PIPER task 'PressButon'; choose one of ['PegInHole', 'PressButton'"),
    (["--robot.image_height=0"], "--robot.image_height and --robot.image_width must be at least 1 pixel, got 0 × 32"),
    (["--dataset.episode_time_s=0"], "--dataset.episode_time_s must last at least one control step (1/30 s), got 0"),
    (["--dataset.num_episodes=0"], "--dataset.num_episodes must be at least 1, got 0"),
    (["--dataset.num_episodes=-3"], "--dataset.num_episodes must be at least 1, got -3"),
    (["--max_attempts=0"], "--max_attempts must be at least 1, got 0"),
    (["--teleop.type=piper_expert", "--teleop.noise=-0.5"], "--teleop.noise is the expert's noise scale and must "
                                                            "be >= 0, got -0.5"),
    (["--robot.seed=-1"], "--robot.seed must be >= 0 (numpy seeds), got -1"),
    (["--robot.task=PegInHole", "--teleop.type=piper_expert", "--teleop.press_depth_mm=[4,4]"],
     "PegInHole's expert has no option press_depth_mm; its options are none"),
    (["--teleop.type=piper_expert", "--teleop.operator=novice"],
     "Unknown --teleop.operator 'novice'; the operator profiles are ['scripted', 'better', 'okay', 'worse']"),
])
def test_record_refuses_a_bad_option_and_writes_nothing(tmp_path, options, message):
    result = record(tmp_path / "ds", *options)
    assert result.returncode == 2, result.stderr[-3000:]
    assert message in result.stderr
    assert "Traceback" not in result.stderr
    assert list(tmp_path.iterdir()) == []


def test_after_a_bad_task_or_seed_the_corrected_command_records(tmp_path):
    root = tmp_path / "ds"
    assert record(root, "--robot.task=PegInHol").returncode == 2
    assert record(root, "--robot.seed=-2").returncode == 2
    result = record(root, "--robot.task=PegInHole", "--dataset.num_episodes=1", "--dataset.episode_time_s=1")
    assert result.returncode == 0, result.stderr[-3000:]
    assert json.loads((root / "meta" / "info.json").read_text())["total_episodes"] == 1


@pytest.mark.parametrize("options, message", [
    (["--episodes=0"], "--episodes must be at least 1, got 0"),
    (["--noise=-1"], "--noise is the expert's noise scale and must be >= 0, got -1.0"),
    (["--tasks=[PressButton,Peg]"], "Unknown PIPER task 'Peg'"),
    (["--tasks=[PressButton,PegInHole]", "--press_depth_mm=[7,15]"],
     "PegInHole's expert has no option press_depth_mm; its options are none"),
    (["--tasks=[PressButton]", "--press_depth_mm=[7]"],
     "press_depth_mm is the range [lo, hi] of a press's commanded depth into its button, with 0 <= lo <= hi <= 24 mm; "
     "got [7.0]"),
    (["--tasks=[PressButton]", "--press_depth_mm=[15,7]"],
     "press_depth_mm is the range [lo, hi] of a press's commanded depth into its button"),
    (["--image_width=0"], "--image_height and --image_width must be at least 1 pixel, got 128 × 0"),
    (["--episodes=3", "--operators={better: 2, worse: 2}"],
     "--operators {'better': 2, 'worse': 2} adds up to 4 episodes, but --episodes is 3; the counts must add up to it"),
    (["--episodes=3", "--operators={better: 1, novice: 2}"],
     "Unknown operator in --operators 'novice'; the operator profiles are ['scripted', 'better', 'okay', 'worse']"),
    (["--episodes=3", "--operators={better: 3, worse: 0}"],
     "--operators gives 'worse' 0 episodes; each profile's count is a whole number of at least 1"),
])
def test_record_demos_refuses_a_bad_option_before_recording_any_task(tmp_path, options, message):
    result = run([str(BIN / "lerobot-imagine"), "record-demos", f"--root={tmp_path}", *options])
    assert result.returncode == 2, result.stderr[-3000:]
    assert message in result.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory):
    return save_tiny_flow_base(tmp_path_factory.mktemp("policy"), size=32)


def lerobot_eval(policy, out, *options):
    return run([str(BIN / "lerobot-eval"), f"--policy.path={policy}", "--policy.device=cpu", "--env.type=piper",
                "--env.observation_height=32", "--env.observation_width=32", "--env.episode_length=3",
                "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={out}", *options])


def test_lerobot_eval_takes_the_task_with_or_without_its_v0_suffix(tiny_policy, tmp_path):
    for task in ("PressButton", "PressButton-v0"):
        result = lerobot_eval(tiny_policy, tmp_path / task, f"--env.task={task}")
        assert result.returncode == 0, result.stderr[-3000:]
        assert (tmp_path / task / "eval_info.json").is_file()


@pytest.mark.parametrize("options, message", [
    (["--env.observation_height=0"], "--env.observation_height and --env.observation_width must be at least 1 "
                                     "pixel, got 0 × 32"),
    (["--env.task=PushButton"], "Unknown PIPER task 'PushButton'"),
    (["--env.episode_length=0"], "--env.episode_length must be at least 1 control step"),
])
def test_lerobot_eval_refuses_a_bad_env_option_up_front(tiny_policy, tmp_path, options, message):
    result = lerobot_eval(tiny_policy, tmp_path / "eval", *options)
    assert result.returncode != 0
    assert message in result.stderr
    assert not (tmp_path / "eval").exists()
