"""Resuming ``lerobot-imagine train`` the ways users do it, through the console script: from
a working directory other than the repository's (packaged presets); a run copied to another
folder resumes into the copy and leaves the original untouched; a missing or dangling
``checkpoints/last`` deletes nothing and a stale world-model-inputs file is rebuilt; a
resume with another task, base or method is refused, naming both values."""

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest
from support.console import BIN, ENV
from support.tiny_parts import save_tiny_flow_base

from lerobot_imagine.policies.vtlwm import VTLWMPolicy
from lerobot_imagine.rl.prepare import FILE_NAME, world_model_inputs_are_current

#: One warm-up episode, a VTLWM of the packaged quick preset trained for 2 steps, 1 RL step.
FIRST = ["--warmup_episodes=1", "--warmup_steps=1", "--rounds=0", "--episodes_per_round=1", "--steps_per_round=1",
         "--world_model_preset=configs/vtlwm/cpu_quick.json", "--world_model_steps=2", "--image_size=32", "--episode_length=25", "--batch_size=4", "--eval_episodes=0"]


def train(cwd: Path, out: Path, *extra: str, base: Path | None = None, task: str = "PressButton"):
    """``lerobot-imagine train`` in ``cwd`` with the packaged presets, named as from the
    repository root or not at all."""
    return subprocess.run([str(BIN / "lerobot-imagine"), "train", f"--task={task}",
                           f"--base_policy_path={base or cwd / 'base'}", f"--output_dir={out}", *FIRST, *extra],
                          capture_output=True, text=True, timeout=900, env=ENV, cwd=cwd)


def succeeded(result) -> str:
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    return result.stdout + result.stderr


def snapshot(folder: Path) -> dict[str, tuple]:
    """Every file and link under ``folder``: size and modification time, or link target."""
    entries = {}
    for path in sorted(folder.rglob("*")):
        key = str(path.relative_to(folder))
        if path.is_symlink():
            entries[key] = ("link", os.readlink(path))
        elif path.is_file():
            entries[key] = (path.stat().st_size, path.stat().st_mtime_ns)
    return entries


def steps(run_dir: Path) -> int:
    return json.loads((run_dir / "checkpoints" / "last" / "training_state" / "training_step.json").read_text())["step"]


def episodes(out: Path) -> int:
    return json.loads((out / "buffer" / "transitions" / "meta" / "info.json").read_text())["total_episodes"]


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    """A working directory that is not the repository, with a tiny base in it."""
    work = tmp_path_factory.mktemp("resume")
    save_tiny_flow_base(work / "base")
    return work


@pytest.fixture(scope="module")
def original(parts):
    out = parts / "original"
    succeeded(train(parts, out))
    return out


def test_train_runs_from_another_working_directory_with_the_packaged_presets(parts, original):
    assert Path.cwd() != parts and not (parts / "configs").exists()
    assert steps(original / "train") == 1 and steps(original / "world_model") == 2
    recorded = json.loads((original / "run.json").read_text())
    assert recorded["task"] == "PressButton" and recorded["base_policy_path"] == str((parts / "base").resolve())


def test_a_copied_run_resumes_into_the_copy_and_leaves_the_original_untouched(parts, original):
    before = snapshot(original)
    copy = parts / "elsewhere" / "copy"
    # A copy that follows links (cp -rL): checkpoints/last becomes a folder of its own.
    shutil.copytree(original, copy, symlinks=False)
    log = succeeded(train(parts, copy, "--rounds=1", "--resume=true"))

    assert snapshot(original) == before
    assert "training the VTLWM" not in log and "warm-up episodes" not in log
    assert steps(copy / "train") == 2 and episodes(copy) == 2
    config = json.loads((copy / "train" / "checkpoints" / "last" / "pretrained_model" / "train_config.json")
                        .read_text())
    here = copy.resolve()
    assert Path(config["output_dir"]) == here / "train"
    assert Path(config["dataset"]["root"]) == here / "buffer" / "transitions"
    assert Path(config["policy"]["world_model_inputs_path"]) == here / "buffer" / FILE_NAME
    assert Path(config["policy"]["world_model_path"]).is_relative_to(here / "world_model")
    # The folder that was `last` is kept, renamed: nothing of the copy is deleted.
    assert (copy / "train" / "checkpoints" / "last.copied" / "pretrained_model" / "model.safetensors").is_file()


def test_a_missing_or_dangling_last_checkpoint_deletes_nothing_and_stale_inputs_are_rebuilt(parts, original):
    run = parts / "links"
    shutil.copytree(original, run, symlinks=True)
    # A copy that dropped the links (rsync -r, a FAT drive): the world model has no `last`.
    (run / "world_model" / "checkpoints" / "last").unlink()
    # The newest RL checkpoint (000002) deleted to save disk: `last` dangles.
    (run / "train" / "checkpoints" / "last").unlink()
    (run / "train" / "checkpoints" / "last").symlink_to("000002")
    # World-model inputs made before the buffer's last episode, by the code before fingerprints.
    from safetensors.torch import load_file, save_file

    inputs = load_file(str(run / "buffer" / FILE_NAME))
    save_file({key: value[:-1].contiguous() for key, value in inputs.items()}, str(run / "buffer" / FILE_NAME))
    before = snapshot(run)

    log = succeeded(train(parts, run, "--warmup_steps=2", "--resume=true"))

    after = snapshot(run)
    relinked = {"world_model/checkpoints/last", "train/checkpoints/last", f"buffer/{FILE_NAME}"}
    kept = {key: value for key, value in before.items()
            if key.split("/")[0] in ("buffer", "world_model", "train") and key not in relinked
            and not key.endswith("/lock")}  # a writer's lock file is taken again on every open
    assert {key: after.get(key) for key in kept} == kept
    assert "training the VTLWM" not in log and "moved to" not in log
    assert steps(run / "world_model") == 2 and steps(run / "train") == 2
    world_model = VTLWMPolicy.from_pretrained(run / "world_model" / "checkpoints" / "last" / "pretrained_model")
    assert world_model_inputs_are_current(run / "buffer", world_model)

    # Resumed again with nothing new in the buffer, the inputs are kept as they are.
    assert "are current" in succeeded(train(parts, run, "--warmup_steps=3", "--resume=true"))


@pytest.mark.parametrize(("change", "recorded", "asked"), [
    ({"task": "PegInHole"}, "PressButton", "--task=PegInHole"),
    ({"base": "other_base"}, "base", "--base_policy_path="),
    ({"extra": "--use_world_model=false"}, "--use_world_model=true", "--use_world_model=false"),
])
def test_resuming_with_another_task_base_or_method_is_refused_naming_both(parts, original, change, recorded, asked):
    before = snapshot(original)
    if "base" in change:
        save_tiny_flow_base(parts / "other_base", seed=1)
        recorded, asked = str((parts / "base").resolve()), f"--base_policy_path={parts / 'other_base'}"
    result = train(parts, original, "--resume=true", *([change["extra"]] if "extra" in change else []),
                   base=parts / change["base"] if "base" in change else None, task=change.get("task", "PressButton"))
    assert result.returncode != 0
    message = result.stderr.strip().splitlines()[-1]
    assert "Cannot resume the run" in message and recorded in message and asked in message, message
    assert snapshot(original) == before
