"""Recording camera and torque streams as real LeRobotDatasets on disk."""

import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest
from lerobot.datasets import LeRobotDataset
from support.console import BIN, as_from_a_terminal, run

from lerobot_imagine.envs import JOINT_NAMES
from lerobot_imagine.recording import episode_outcomes
from lerobot_imagine.recording.record import PiperDatasetConfig, PiperRecordConfig, record
from lerobot_imagine.robots import PiperSim, PiperSimConfig
from lerobot_imagine.teleoperators import PiperExpertConfig

SMALL = ["--robot.image_height=48", "--robot.image_width=48"]


def load(root):
    return LeRobotDataset("local/piper", root=root, video_backend="pyav")


def config(root, episodes=1, task="PressButton", **kwargs):
    return PiperRecordConfig(
        robot=PiperSimConfig(task=task, image_height=32, image_width=32),
        dataset=PiperDatasetConfig(repo_id="local/piper", root=str(root), num_episodes=episodes),
        **kwargs,
    )


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Two expert episodes recorded by the real command."""
    root = tmp_path_factory.mktemp("rec") / "press"
    result = run([str(BIN / "lerobot-imagine"), "record", "--robot.task=PressButton", *SMALL,
                  "--dataset.repo_id=local/piper", f"--dataset.root={root}", "--dataset.num_episodes=2"])
    assert result.returncode == 0, result.stderr[-3000:]
    assert "saved 2 episode(s)" in result.stdout
    return root


def test_recorded_dataset_has_the_documented_layout(recorded):
    ds = load(recorded)
    assert ds.num_episodes == 2
    features = ds.meta.features
    assert features["observation.state"]["names"] == [f"{j}.pos" for j in JOINT_NAMES]
    assert features["observation.torque"]["names"] == [f"{j}.effort" for j in JOINT_NAMES]
    assert features["action"]["shape"] == (14,)
    for cam in ("left_wrist", "right_wrist", "top"):
        assert features[f"observation.images.{cam}"]["dtype"] == "video"
    frame = ds[40]
    assert frame["observation.images.top"].shape == (3, 48, 48)
    assert frame["observation.images.top"].std() > 0.01  # decoded on CPU, a real picture
    assert frame["task"].startswith("Press the left button")
    # Efforts are recorded in physical units and carry the gravity torque.
    assert abs(float(frame["observation.torque"][1])) > 1.0


def test_outcomes_are_stored_per_frame_and_per_episode(recorded):
    ds = load(recorded)
    outcomes = episode_outcomes(ds)
    assert [o["seed"] for o in outcomes] == [0, 1]
    assert all(o["success"] and not o["severe_failure"] for o in outcomes)
    frames = ds.hf_dataset.with_format("numpy")[:]
    done = frames["next.done"]
    ends = np.flatnonzero(done)
    assert len(ends) == 2 and ends[-1] == len(done) - 1
    assert frames["next.success"][ends].all() and not frames["next.success"][: ends[0]].any()
    assert frames["episode.success"].all()


def test_recorded_dataset_trains_a_stock_lerobot_policy(recorded, tmp_path):
    out = tmp_path / "act"
    result = run([
        str(BIN / "lerobot-train"), "--policy.type=act", "--policy.pretrained_backbone_weights=null",
        "--policy.device=cpu", "--policy.push_to_hub=false", "--policy.chunk_size=10", "--policy.n_action_steps=10",
        "--dataset.repo_id=local/piper", f"--dataset.root={recorded}", "--dataset.video_backend=pyav",
        "--steps=2", "--batch_size=2", "--num_workers=0", "--save_freq=2", "--wandb.enable=false",
        f"--output_dir={out}",
    ])
    assert result.returncode == 0, result.stderr[-3000:]
    assert (out / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors").exists()


def test_keep_success_discards_failed_episodes(tmp_path):
    cfg = config(tmp_path / "ds", episodes=2, task="PegInHole", keep="success", max_attempts=12,
                 teleop=PiperExpertConfig(noise=2.5))
    dataset = record(cfg)
    outcomes = episode_outcomes(dataset)
    assert len(outcomes) == 2 and all(o["success"] for o in outcomes)
    assert outcomes[-1]["seed"] > 1  # some seeds failed and were skipped


def test_keep_all_records_failures_with_their_outcome(tmp_path):
    dataset = record(config(tmp_path / "ds", episodes=3, task="PegInHole", teleop=PiperExpertConfig(noise=2.5)))
    outcomes = episode_outcomes(dataset)
    assert len(outcomes) == 3 and not all(o["success"] for o in outcomes)


def test_sigint_mid_episode_keeps_finished_episodes_and_resume_appends(tmp_path):
    root = tmp_path / "ds"
    cmd = [str(BIN / "lerobot-imagine"), "record", "--robot.task=PressButton", *SMALL, "--realtime=true",
           "--dataset.repo_id=local/piper", f"--dataset.root={root}", "--dataset.num_episodes=20"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, MUJOCO_GL="egl"), preexec_fn=as_from_a_terminal())
    deadline = time.time() + 240
    info = root / "meta" / "info.json"
    while time.time() < deadline and not (info.exists() and json.loads(info.read_text())["total_episodes"] >= 1):
        time.sleep(0.5)
    time.sleep(2.0)  # well inside the next episode (about 6 s each in real time)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-3000:]
    ds = load(root)
    kept = ds.num_episodes
    assert 1 <= kept < 20
    assert len(ds.hf_dataset) == sum(o["length"] for o in episode_outcomes(ds))
    ds[len(ds) - 1]  # the last frame decodes: no half-written episode
    result = run([str(BIN / "lerobot-imagine"), "record", "--robot.task=PressButton", *SMALL, "--resume=true",
                  "--dataset.repo_id=local/piper", f"--dataset.root={root}", "--dataset.num_episodes=1"])
    assert result.returncode == 0, result.stderr[-3000:]
    outcomes = episode_outcomes(load(root))
    assert len(outcomes) == kept + 1
    assert [o["seed"] for o in outcomes] == list(range(kept + 1))


class FaultySim(PiperSim):
    """A robot whose observations go bad during its second episode."""

    fault = "camera"

    def get_observation(self):
        obs = super().get_observation()
        if self.episode_seed >= 1 and self._steps > 5:
            if self.fault == "camera":
                del obs["top"]
            elif self.fault == "torque":
                del obs["right_gripper.effort"]
            elif self.fault == "nan":
                obs["left_joint2.effort"] = float("nan")
        return obs


@pytest.mark.parametrize(
    "fault, message",
    [
        ("camera", "missing camera 'top'"),
        ("torque", "observation.torque needs 14 values .* lacks \\['right_gripper.effort'\\]"),
        ("nan", "observation.torque has NaN or inf values for \\['left_joint2.effort'\\]"),
    ],
)
def test_bad_observation_is_a_clear_error_and_loses_no_episode(tmp_path, fault, message):
    cfg = config(tmp_path / "ds", episodes=3)
    robot = FaultySim(cfg.robot)
    robot.fault = fault
    with pytest.raises(ValueError, match=message):
        record(cfg, robot=robot)
    ds = load(tmp_path / "ds")
    assert ds.num_episodes == 1 and episode_outcomes(ds)[0]["success"]


def test_name_clash_is_refused_without_touching_the_existing_dataset(tmp_path):
    record(config(tmp_path / "ds"))
    before = sorted(p.relative_to(tmp_path) for p in (tmp_path / "ds").rglob("*"))
    with pytest.raises(FileExistsError, match="already exists.*--resume=true"):
        record(config(tmp_path / "ds"))
    assert sorted(p.relative_to(tmp_path) for p in (tmp_path / "ds").rglob("*")) == before
    assert load(tmp_path / "ds").num_episodes == 1


def test_offline_push_fails_clearly_after_the_local_dataset_is_complete(tmp_path):
    root = tmp_path / "ds"
    result = run([str(BIN / "lerobot-imagine"), "record", "--robot.task=PressButton", *SMALL,
                  "--dataset.repo_id=someone/piper", f"--dataset.root={root}", "--dataset.num_episodes=1",
                  "--dataset.push_to_hub=true"])
    assert result.returncode == 1
    assert "Could not push someone/piper to the hub" in result.stdout
    assert "local dataset" in result.stdout and "is complete" in result.stdout
    assert LeRobotDataset("someone/piper", root=root, video_backend="pyav").num_episodes == 1


def test_bare_lerobot_record_drives_the_sim_with_the_expert(tmp_path):
    root = tmp_path / "cli"
    result = run([
        str(BIN / "lerobot-record"), "--robot.type=piper_sim", "--robot.task=PressButton", *SMALL,
        "--teleop.type=piper_expert", "--dataset.repo_id=local/piper", f"--dataset.root={root}",
        "--dataset.num_episodes=1", "--dataset.episode_time_s=1", "--dataset.reset_time_s=0",
        "--dataset.push_to_hub=false", "--dataset.single_task=press", "--play_sounds=false",
    ])
    assert result.returncode == 0, result.stderr[-3000:]
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 1 and info["robot_type"] == "piper_sim"
    # The bare CLI folds every float into observation.state (positions and efforts);
    # `lerobot-imagine record` is the command that keeps observation.torque separate.
    assert info["features"]["observation.state"]["shape"] == [28]


def test_record_demos_writes_one_dataset_per_task(tmp_path):
    result = run([str(BIN / "lerobot-imagine"), "record-demos", "--tasks=[USBPlugIn,PegInHole]", "--episodes=1",
                  f"--root={tmp_path}", "--image_height=32", "--image_width=32"])
    assert result.returncode == 0, result.stderr[-3000:]
    assert "| USBPlugIn | 1 | 1 |" in result.stdout and "| PegInHole | 1 | 1 |" in result.stdout
    for task in ("USBPlugIn", "PegInHole"):
        ds = LeRobotDataset(f"local/piper_{task.lower()}", root=tmp_path / task, video_backend="pyav")
        assert ds.num_episodes == 1 and episode_outcomes(ds)[0]["success"]
