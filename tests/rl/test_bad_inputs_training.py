"""Bad inputs to the training commands, given as a new user gives them: through the console
scripts, offline.  Each is refused before anything is collected or created, with a message
that names the offending value and what was expected."""

import subprocess
from pathlib import Path

import pytest
from support.console import BIN, ENV
from support.tiny_parts import save_tiny_flow_base


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bad_inputs")
    save_tiny_flow_base(folder / "base")
    return folder


def refused(work: Path, *args: str) -> str:
    """Run ``lerobot-imagine <args>`` in ``work``; it must fail; its last line of stderr."""
    result = subprocess.run([str(BIN / "lerobot-imagine"), *args], capture_output=True, text=True, timeout=300,
                            env=ENV, cwd=work)
    assert result.returncode != 0, result.stdout[-3000:]
    return result.stderr.strip().splitlines()[-1]


def created(work: Path) -> set[str]:
    return {p.name for p in work.iterdir()}


@pytest.mark.parametrize(("args", "message"), [
    (["train", "--base_policy_path=outputs/base/PresButton", "--output_dir=run"],
     "No such folder: outputs/base/PresButton"),
    (["train", "--base_policy_path=base", "--world_model_path=vtlwm_typo", "--output_dir=run"],
     "No such folder: vtlwm_typo, and no hub model vtlwm_typo in the local hub cache"),
    (["train", "--base_policy_path=base", "--output_dir=runn", "--resume=true"], "No such folder: runn"),
    (["prepare-buffer", "--buffer=run/bufer", "--world_model_path=base"], "No replay buffer at run/bufer"),
    (["eval-world-model", "--world_model_path=outputs/vtlwm_typo", "--heldout=[base]", "--output_dir=eval"],
     "No such folder: outputs/vtlwm_typo"),
    (["critic-discrimination", "--tasks=[PressButton]", "--dsrl=runs/dsrl_typo", "--imagine_rl=runs/imagine",
      "--held_out=held_out", "--output_dir=discrimination"], "No such folder: runs/dsrl_typo"),
])
def test_a_mistyped_path_says_no_such_folder_and_creates_nothing(work, args, message):
    before = created(work)
    last = refused(work, *args)
    assert last.startswith("FileNotFoundError: ") and message in last, last
    assert created(work) == before


def test_a_flow_base_given_as_world_model_is_refused_before_any_episode(work):
    last = refused(work, "train", "--base_policy_path=base", "--world_model_path=base", "--output_dir=run")
    assert "The world model base is a flow_base checkpoint; expected a vtlwm checkpoint" in last, last
    assert not (work / "run").exists()


def test_lerobot_eval_without_a_camera_the_base_needs_names_it(work):
    result = subprocess.run([str(BIN / "lerobot-eval"), f"--policy.path={work / 'base'}", "--policy.device=cpu",
                             "--env.type=piper", "--env.task=PressButton-v0", "--env.cameras=[top]",
                             "--env.observation_height=32", "--env.observation_width=32", "--eval.n_episodes=1",
                             "--eval.batch_size=1", f"--output_dir={work / 'eval_one_camera'}"],
                            capture_output=True, text=True, timeout=300, env=ENV, cwd=work)
    assert result.returncode != 0, result.stdout[-3000:]
    last = [line for line in result.stderr.splitlines() if line.startswith("ValueError")][-1]
    assert last.startswith("ValueError: flow_base needs the cameras observation.images.left_wrist, "
                           "observation.images.right_wrist, observation.images.top; observation.images.left_wrist, "
                           "observation.images.right_wrist missing from the batch (its cameras: "
                           "observation.images.top)."), last


def test_evaluation_seeds_that_overlap_the_buffers_are_refused(work):
    result = subprocess.run([str(BIN / "lerobot-imagine"), "train", "--base_policy_path=base", "--output_dir=run",
                             "--warmup_episodes=20", "--rounds=2", "--episodes_per_round=10", "--seed=990",
                             "--eval_seed=1000"], capture_output=True, text=True, timeout=300, env=ENV, cwd=work)
    assert result.returncode != 0
    assert ("ValueError: eval_seed=1000: the evaluation seeds 1000..1049 overlap the buffer's seeds 990..1029 "
            "(seed=990)") in result.stderr, result.stderr[-3000:]
    assert not (work / "run").exists()
