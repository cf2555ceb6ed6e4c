"""A killed recorder keeps every finished episode: SIGTERM, SIGHUP and SIGKILL of the real
``lerobot-imagine record`` and ``lerobot-imagine pipeline`` commands, a full disk and a
power cut in the middle of a write, each followed by loading the LeRobotDataset and
``--resume=true``."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets import LeRobotDataset
from support.console import BIN, ENV, as_from_a_terminal

from lerobot_imagine.recording import episode_outcomes

TINY = ["--robot.task=PressButton", "--robot.image_height=32", "--robot.image_width=32"]


def record_cmd(root, episodes, *extra):
    return [str(BIN / "lerobot-imagine"), "record", *TINY, "--dataset.repo_id=local/piper",
            f"--dataset.root={root}", f"--dataset.num_episodes={episodes}", *extra]


def episodes_on_disk(root) -> int:
    info = Path(root) / "meta" / "info.json"
    return json.loads(info.read_text())["total_episodes"] if info.is_file() else 0


def wait_for(condition, proc, timeout=300):
    deadline = time.time() + timeout
    while not condition():
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.time() < deadline, "timed out"
        time.sleep(0.01)


def check_complete(root) -> list[dict]:
    """The dataset loads, holds whole episodes only, and its last frame decodes."""
    ds = LeRobotDataset("local/piper", root=root, video_backend="pyav")
    outcomes = episode_outcomes(ds)
    assert ds.num_episodes == len(outcomes) >= 1
    assert len(ds.hf_dataset) == sum(o["length"] for o in outcomes)
    done = np.flatnonzero(ds.hf_dataset.with_format("numpy")["next.done"])
    assert len(done) == len(outcomes) and done[-1] == len(ds.hf_dataset) - 1
    ds[len(ds) - 1]
    return outcomes


def check_resume_extends(root, kept: int, *extra) -> None:
    result = subprocess.run(record_cmd(root, 1, "--resume=true", *extra), capture_output=True, text=True,
                            env=ENV, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    outcomes = check_complete(root)
    assert [o["seed"] for o in outcomes] == list(range(kept + 1))


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_sigterm_and_sighup_stop_at_a_control_step_keeping_finished_episodes(tmp_path, sig):
    root = tmp_path / "ds"
    proc = subprocess.Popen(record_cmd(root, 50, "--dataset.video=false"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=ENV, preexec_fn=as_from_a_terminal())
    wait_for(lambda: episodes_on_disk(root) >= 2, proc)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig, err[-3000:]
    kept = len(check_complete(root))
    assert 2 <= kept < 50
    assert f"saved {kept} episode(s)" in out and f"Stopped by {sig.name}" in out
    check_resume_extends(root, kept, "--dataset.video=false")


@pytest.mark.parametrize("moment", ["between episodes", "while an episode is written"])
def test_sigkill_loses_only_the_episode_in_progress(tmp_path, moment):
    root = tmp_path / "ds"
    staging = tmp_path / ".ds.episode" / "writing"
    proc = subprocess.Popen(record_cmd(root, 50), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=ENV)
    if moment == "between episodes":
        wait_for(lambda: episodes_on_disk(root) >= 2 and not staging.exists(), proc)
    else:  # LeRobot is encoding the videos and writing the parquet file of the third episode
        wait_for(lambda: episodes_on_disk(root) >= 2 and staging.exists(), proc)
    seen = episodes_on_disk(root)
    proc.kill()
    proc.communicate(timeout=60)
    kept = len(check_complete(root))
    assert kept == seen
    check_resume_extends(root, kept)


def test_pipeline_killed_while_recording_demonstrations_continues(tmp_path):
    out = tmp_path / "pipeline"
    demos = out / "demos" / "PressButton"
    cmd = [str(BIN / "lerobot-imagine"), "pipeline", f"--output_dir={out}", "--demos=4", "--demo_noise=0",
           "--image_size=32", "--base_steps=1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    wait_for(lambda: episodes_on_disk(demos) >= 2, proc)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, stderr[-3000:]
    kept = len(check_complete(demos))
    assert 2 <= kept <= 4 and "the same command continues" in stdout

    # The same command again: the recorder appends the missing demonstrations, then training starts.
    again = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV,
                             start_new_session=True)
    lines = []
    try:
        for line in again.stdout:
            lines.append(line)
            if "training the base policy" in line:
                break
    finally:
        os.killpg(again.pid, signal.SIGKILL)
        again.communicate(timeout=60)
    assert any("training the base policy" in line for line in lines), "".join(lines)[-3000:]
    outcomes = check_complete(demos)
    assert len(outcomes) == 4 and len({o["seed"] for o in outcomes}) == 4


FAULTS = {
    # A full disk: every write fails with ENOSPC once three episodes are in.
    "full disk": """
import builtins, errno, io, os
import lerobot_imagine.recording.episode_store as store
real_append = store.EpisodeStore.append
def append(self, *args, **kwargs):
    if self.total_episodes >= 3:
        real_open = builtins.open
        def full(file, mode="r", *a, **k):
            if any(c in mode for c in "wax+"):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(file))
            return real_open(file, mode, *a, **k)
        builtins.open = io.open = full
    return real_append(self, *args, **kwargs)
store.EpisodeStore.append = append
""",
    # A power cut in the middle of publishing the fourth episode: the process vanishes
    # once its data and episode metadata are in the dataset, before its info.json.
    "power cut": """
import os
import lerobot_imagine.recording.episode_store as store
real_replace = os.replace
def replace(source, target):
    real_replace(source, target)
    if str(target).endswith("meta/episodes/chunk-000/file-003.parquet"):
        os._exit(1)
store.os.replace = replace
""",
}


@pytest.mark.parametrize("fault", list(FAULTS))
def test_full_disk_and_power_cut_mid_write_keep_finished_episodes(tmp_path, fault):
    root = tmp_path / "ds"
    script = FAULTS[fault] + "import sys\nfrom lerobot_imagine.cli import main\nsys.argv[0] = 'lerobot-imagine'\nmain()\n"
    cmd = record_cmd(root, 6, "--dataset.video=false")
    result = subprocess.run([sys.executable, "-c", script, *cmd[1:]], capture_output=True, text=True, env=ENV,
                            timeout=300)
    assert result.returncode == 1, result.stderr[-3000:]
    if fault == "full disk":
        assert "Writing the dataset failed" in result.stdout and "No space left on device" in result.stdout
        assert len(check_complete(root)) == 3
        check_resume_extends(root, 3, "--dataset.video=false")
    else:  # the next run finishes publishing the complete fourth episode
        check_resume_extends(root, 4, "--dataset.video=false")
