"""Recording operators of mixed skill through the console scripts: ``record-demos
--operators`` records the mix asked for, each episode with its operator beside its outcome
and the actions that operator takes on that seed; ``record --teleop.operator`` records one
profile, and the expert records as ``scripted`` unless told otherwise."""

import numpy as np
from lerobot.datasets import LeRobotDataset
from support.console import BIN, run

from lerobot_imagine.envs import PiperEnv
from lerobot_imagine.recording import episode_outcomes
from lerobot_imagine.recording.record import PiperDatasetConfig, PiperRecordConfig, record
from lerobot_imagine.robots import PiperSimConfig
from lerobot_imagine.teleoperators import PiperExpertConfig

SIZE = 32


def expert_actions(task: str, seed: int, operator: str, steps: int) -> np.ndarray:
    env = PiperEnv(task, cameras=())
    env.reset(seed=seed)
    expert = env.make_expert(seed=seed, operator=operator)
    actions = []
    for _ in range(steps):
        actions.append(expert())
        env.step(actions[-1])
    return np.array(actions)


def test_record_demos_records_the_mix_asked_for(tmp_path):
    result = run([str(BIN / "lerobot-imagine"), "record-demos", "--tasks=[PressButton]", "--episodes=3",
                  "--operators={better: 1, worse: 2}", "--keep=all", f"--root={tmp_path}", f"--image_height={SIZE}",
                  f"--image_width={SIZE}", "--video=false", "--seed=4"])
    assert result.returncode == 0, result.stderr[-3000:]
    dataset = LeRobotDataset("local/piper_pressbutton", root=tmp_path / "PressButton")
    outcomes = episode_outcomes(dataset)
    assert [o["operator"] for o in outcomes] == ["better", "worse", "worse"]
    assert [o["seed"] for o in outcomes] == [4, 5, 6]  # the second operator goes on from the first's seeds
    row = next(line for line in result.stdout.splitlines() if line.startswith("| PressButton | 3 |"))
    assert "better 1 / " in row and "worse 2 / " in row
    # Each episode is its operator's: the recorded actions are the ones it takes on that seed.
    frames = dataset.hf_dataset.with_format("numpy")[:]
    for o in outcomes:
        recorded = frames["action"][frames["episode_index"] == o["episode_index"]]
        np.testing.assert_allclose(recorded, expert_actions("PressButton", o["seed"], o["operator"], len(recorded)),
                                   atol=1e-6)


def test_record_takes_one_operator_and_the_expert_is_scripted_by_default(tmp_path):
    result = run([str(BIN / "lerobot-imagine"), "record", "--robot.task=PegInHole", f"--robot.image_height={SIZE}",
                  f"--robot.image_width={SIZE}", "--teleop.type=piper_expert", "--teleop.operator=okay",
                  "--dataset.repo_id=local/okay", f"--dataset.root={tmp_path / 'okay'}", "--dataset.video=false",
                  "--dataset.num_episodes=2", "--dataset.episode_time_s=0.5"])
    assert result.returncode == 0, result.stderr[-3000:]
    outcomes = episode_outcomes(LeRobotDataset("local/okay", root=tmp_path / "okay"))
    assert [(o["operator"], o["seed"]) for o in outcomes] == [("okay", 0), ("okay", 1)]

    default = record(PiperRecordConfig(
        robot=PiperSimConfig(task="PegInHole", image_height=SIZE, image_width=SIZE),
        teleop=PiperExpertConfig(),
        dataset=PiperDatasetConfig(repo_id="local/scripted", root=str(tmp_path / "scripted"), num_episodes=1,
                                   episode_time_s=0.2, video=False),
    ))
    assert episode_outcomes(default)[0]["operator"] == "scripted"
