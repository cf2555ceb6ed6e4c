"""LeRobot's own console scripts (``lerobot-train``, ``lerobot-eval``) run as subprocesses,
their output in a log file, and what the project reads back from their run folders."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent


def run(cmd: list[str], log: Path) -> None:
    """Run a LeRobot command, its output into ``log``; fail with the log's tail."""
    log.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    with log.open("w") as out:
        code = subprocess.run(cmd, stdout=out, stderr=subprocess.STDOUT, env=env).returncode
    if code != 0:
        tail = log.read_text()[-3000:]
        raise RuntimeError(f"{Path(cmd[0]).name} failed with exit code {code} (log: {log}):\n{tail}")


def checkpoint(run_dir: Path) -> Path:
    """The ``pretrained_model`` folder of a ``lerobot-train`` run's last checkpoint."""
    return run_dir / "checkpoints" / "last" / "pretrained_model"


def trained_steps(run_dir: Path) -> int:
    """Optimizer steps in a ``lerobot-train`` run's last checkpoint (0 when it has none)."""
    state = run_dir / "checkpoints" / "last" / "training_state" / "training_step.json"
    return int(json.loads(state.read_text())["step"]) if state.is_file() else 0


_METRIC = re.compile(r"(\w+):(-?[0-9.]+(?:e[-+]?[0-9]+)?)(?=\s|$)")


def last_logged_metrics(log: Path) -> dict[str, float]:
    """The metrics of the last ``step:...`` line ``lerobot-train`` logged (empty if none)."""
    lines = [line for line in log.read_text().splitlines() if " step:" in line] if log.is_file() else []
    if not lines:
        return {}
    return {key: float(value) for key, value in _METRIC.findall(lines[-1].split(" step:", 1)[1])}


def lerobot_eval(policy: Path, task: str, image_size: int, episodes: int, out: Path, log: Path,
                 batch_size: int = 10, device: str = "cpu", episode_length: int | None = None) -> dict:
    """``lerobot-eval`` of a checkpoint in the ``piper`` sim: successes and episodes."""
    length = [] if episode_length is None else [f"--env.episode_length={episode_length}"]
    run([str(BIN / "lerobot-eval"), f"--policy.path={policy}", f"--policy.device={device}",
         "--env.type=piper", f"--env.task={task.removesuffix('-v0')}-v0", f"--env.observation_height={image_size}",
         f"--env.observation_width={image_size}", f"--eval.n_episodes={episodes}",
         f"--eval.batch_size={min(batch_size, episodes)}", f"--output_dir={out}", *length], log)
    metrics = json.loads((out / "eval_info.json").read_text())["per_task"][0]["metrics"]
    return {"successes": int(sum(metrics["successes"])), "episodes": len(metrics["successes"])}
