"""The in-process trainer's checkpoints are published atomically: a full disk (a failing
writer) or a power cut (the process ending in the middle of the write) leaves the earlier
checkpoints and ``checkpoints/last`` as they were, and the next save succeeds."""

import os
import subprocess
import sys
from pathlib import Path

import torch
from lerobot.common.train_utils import save_checkpoint, update_last_checkpoint
from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.processor import make_default_pre_post_processors
from support.disk_faults import message_of_write_on_full_disk  # noqa: E402
from support.tiny_parts import features  # noqa: E402

from lerobot_imagine.lerobot_runs import publish_checkpoint, relink_last_checkpoint, trained_steps
from lerobot_imagine.policies.flow_base import FlowBaseConfig, FlowBasePolicy


def save(run_dir: Path, step: int) -> Path:
    """A real LeRobot checkpoint of a tiny policy at ``step``, as ``FastLearner.save`` writes it."""
    torch.manual_seed(step)
    config = features(FlowBaseConfig(device="cpu", push_to_hub=False, image_size=32))
    policy = FlowBasePolicy(config)
    stats = {"action": {"mean": torch.zeros(14), "std": torch.ones(14)},
             "observation.state": {"mean": torch.zeros(14), "std": torch.ones(14)}}
    pre, post = make_default_pre_post_processors(config, stats)
    cfg = TrainPipelineConfig(dataset=DatasetConfig(repo_id="local/buffer_transitions"), policy=config,
                              output_dir=run_dir, steps=step, batch_size=2, job_name="imagine_rl")
    checkpoint_dir = run_dir / "checkpoints" / f"{step:06d}"
    optimizer = torch.optim.Adam(policy.parameters())
    publish_checkpoint(checkpoint_dir, lambda partial: save_checkpoint(partial, step, cfg, policy, optimizer, None,
                                                                        pre, post, batch_size=2))
    update_last_checkpoint(checkpoint_dir)
    return checkpoint_dir


def check_left_at_step_one(run_dir: Path) -> None:
    checkpoints = run_dir / "checkpoints"
    relink_last_checkpoint(run_dir)  # what a resume does first: nothing to change
    assert sorted(p.name for p in checkpoints.iterdir() if not p.name.startswith(".")) == ["000001", "last"]
    assert os.readlink(checkpoints / "last") == "000001" and trained_steps(run_dir) == 1
    save(run_dir, 2)  # the next save replaces what the failed one left
    assert sorted(p.name for p in checkpoints.iterdir()) == ["000001", "000002", "last"]
    assert trained_steps(run_dir) == 2
    assert (checkpoints / "last" / "pretrained_model" / "model.safetensors").is_file()


def test_full_disk_while_saving_keeps_the_last_checkpoint(tmp_path, monkeypatch):
    save(tmp_path, 1)
    message = message_of_write_on_full_disk(monkeypatch, ".000002.partial", lambda: save(tmp_path, 2))
    assert f"Writing the checkpoint {tmp_path / 'checkpoints' / '000002'} failed" in message
    assert "No space left on device" in message and "MiB free there" in message
    assert not (tmp_path / "checkpoints" / ".000002.partial").exists()
    check_left_at_step_one(tmp_path)


def test_power_cut_while_saving_keeps_the_last_checkpoint(tmp_path):
    save(tmp_path, 1)
    # The process ends at the first fsync: every file of step 2 written, nothing renamed.
    script = (f"import os, sys\nsys.path[:0] = {[str(Path(__file__).parent), str(Path(__file__).parents[1])]!r}\n"
              "os.fsync = lambda fd: os._exit(1)\n"
              "from pathlib import Path\nfrom test_checkpoint_durability import save\n"
              f"save(Path({str(tmp_path)!r}), 2)\n")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                            env=dict(os.environ, HF_HUB_OFFLINE="1"))
    assert result.returncode == 1, result.stderr[-3000:]
    assert (tmp_path / "checkpoints" / ".000002.partial" / "pretrained_model" / "model.safetensors").is_file()
    check_left_at_step_one(tmp_path)
