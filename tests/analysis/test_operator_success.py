"""``operator-success`` measures each operator profile's success per task in the simulator:
the scripted expert and a worse operator on the same two PressButton seeds, as a table."""

import sys

import pytest
from support.console import run

from lerobot_imagine.analysis.operator_success import operator_success
from lerobot_imagine.commands.operator_success import OperatorSuccessConfig

COMMAND = [sys.executable, "-m", "lerobot_imagine.commands.operator_success"]


def test_operator_success_prints_each_profiles_rate_on_the_same_seeds():
    result = run([*COMMAND, "--tasks=[PressButton-v0]", "--operators=[scripted,worse]", "--episodes=2", "--seed=2"])
    assert result.returncode == 0, result.stderr[-3000:]
    rows = [line for line in result.stdout.splitlines() if line.startswith("| PressButton |")]
    assert len(rows) == 2
    assert rows[0].startswith("| PressButton | scripted | 2 | 100 % [34, 100] | 0 | 0 | left_button_mm ")
    # Seed 2's worse episode presses the left button too shallow to latch and times out.
    assert rows[1].startswith("| PressButton | worse | 2 | 50 % [9, 91] | 0 | 1 | left_button_mm ")
    assert "4 episodes in" in result.stdout


def test_the_progress_column_is_the_mean_of_each_episodes_maximum():
    one, other = (operator_success("PressButton", "worse", 1, first_seed=seed) for seed in (2, 3))
    both = operator_success("PressButton", "worse", 2, first_seed=2)
    assert (both.successes, both.episodes) == (one.successes + other.successes, 2) == (1, 2)
    assert one.mean_progress["left_latched"] == 0.0 and one.mean_progress["left_button_mm"] < 6.0
    for name, value in both.mean_progress.items():
        assert value == (one.mean_progress[name] + other.mean_progress[name]) / 2


def test_operator_success_refuses_an_unknown_profile_task_or_count():
    with pytest.raises(ValueError, match=r"Unknown operator in --operators 'novice'; the operator profiles are"):
        OperatorSuccessConfig(operators=["scripted", "novice"])
    with pytest.raises(ValueError, match=r"Unknown PIPER task 'Press'"):
        OperatorSuccessConfig(tasks=["Press"])
    with pytest.raises(ValueError, match=r"--episodes must be at least 1, got 0"):
        OperatorSuccessConfig(episodes=0)
