"""``lerobot-imagine record-demos --workers=N``: expert demonstrations from N sim workers at
once land as whole episodes in seed order, frame for frame the dataset one simulator records
for the same seeds; a killed worker loses only its episode in flight, and Ctrl-C (SIGINT to
the whole process group, workers included) keeps every finished episode for
``--resume=true``."""

import os
import signal
import subprocess
from pathlib import Path

import numpy as np
import psutil
import pytest
from lerobot.datasets import LeRobotDataset
from support.console import as_from_a_terminal
from test_recording_kills import BIN, ENV, wait_for

from lerobot_imagine.commands.record_demos import RecordDemosConfig
from lerobot_imagine.recording import episode_outcomes
from lerobot_imagine.recording.episode_store import total_episodes
from lerobot_imagine.recording.record import record

#: PressButton with a little expert noise from seed 1: seed 1 times out (dropped by
#: --keep=success), seeds 2 to 4 succeed.
OPTIONS = {"tasks": ["PressButton"], "episodes": 3, "noise": 0.3, "seed": 1, "keep": "success", "image_height": 32,
           "image_width": 32, "video": False}
KEPT_SEEDS = [2, 3, 4]


def record_demos_cmd(root, **changes):
    options = {**OPTIONS, "tasks": "[PressButton]", "workers": 2, **changes}
    return [str(BIN / "lerobot-imagine"), "record-demos", f"--root={root}", *(f"--{k}={v}" for k, v in options.items())]


def load(root) -> LeRobotDataset:
    return LeRobotDataset("local/piper_pressbutton", root=Path(root) / "PressButton")


@pytest.fixture(scope="module")
def one_simulator(tmp_path_factory):
    """The dataset ``record-demos`` records with one simulator (``--workers=1``)."""
    root = tmp_path_factory.mktemp("one")
    (cfg,) = RecordDemosConfig(**OPTIONS, root=root).record_configs()
    record(cfg)
    return load(root)


def assert_same_dataset(got: LeRobotDataset, expected: LeRobotDataset) -> None:
    """Same episodes (seeds, lengths, outcomes) in the same order, and every frame's every
    column (camera images, state, torque, action, flags, indices) equal."""
    assert episode_outcomes(got) == episode_outcomes(expected)
    assert got.meta.features == expected.meta.features
    assert list(got.meta.tasks.index) == list(expected.meta.tasks.index)
    a, b = got.hf_dataset.with_format("numpy")[:], expected.hf_dataset.with_format("numpy")[:]
    assert sorted(a) == sorted(b)
    for key in b:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def sim_workers(proc) -> list[psutil.Process]:
    """The command's sim worker processes (spawned by multiprocessing, not its resource tracker)."""
    workers = []
    for child in psutil.Process(proc.pid).children():
        try:
            if any("spawn_main" in part for part in child.cmdline()):
                workers.append(child)
        except psutil.ZombieProcess:  # a killed worker the command has not reaped yet
            pass
    return workers


def test_two_workers_record_the_dataset_of_one_losing_only_episodes_in_flight(one_simulator, tmp_path):
    """A worker SIGKILLed mid-episode, then Ctrl-C, then ``--resume=true``:
    the dataset is frame for frame the one simulator's."""
    assert [o["seed"] for o in episode_outcomes(one_simulator)] == KEPT_SEEDS
    dataset = tmp_path / "PressButton"
    proc = subprocess.Popen(record_demos_cmd(tmp_path), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=ENV, start_new_session=True, preexec_fn=as_from_a_terminal())
    wait_for(lambda: total_episodes(dataset) >= 1, proc)
    (worker, _) = sim_workers(proc)
    worker.kill()
    for line in proc.stderr:  # the command notices, starts its workers again, and goes on
        if "died; its episode is run again" in line:
            break
    wait_for(lambda: len([w for w in sim_workers(proc) if w.pid != worker.pid]) == 2, proc)
    restarted = sim_workers(proc)
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal sends Ctrl-C
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGINT, out[-3000:] + err[-3000:]
    assert "Stopped by SIGINT" in out
    kept = load(tmp_path)
    assert 1 <= kept.num_episodes < len(KEPT_SEEDS)  # the finished episodes, whole and in seed order
    assert [o["seed"] for o in episode_outcomes(kept)] == KEPT_SEEDS[:kept.num_episodes]
    assert len(kept.hf_dataset) == sum(o["length"] for o in episode_outcomes(kept))
    assert not psutil.wait_procs([worker, *restarted], timeout=30)[1]  # no worker outlives the command

    # --resume=true appends the missing episodes: the dataset of one simulator.
    missing = len(KEPT_SEEDS) - kept.num_episodes
    result = subprocess.run(record_demos_cmd(tmp_path, resume="true", episodes=missing), capture_output=True,
                            text=True, env=ENV, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert f"| PressButton | {len(KEPT_SEEDS)} | {len(KEPT_SEEDS)} |" in result.stdout
    assert_same_dataset(load(tmp_path), one_simulator)


def test_worker_counts_record_demos_refuses():
    with pytest.raises(ValueError, match="--workers is the number of simulators .* at least 1, got 0"):
        RecordDemosConfig(workers=0)
