"""LeRobot's run folders and console scripts, known in one place: ``lerobot-train`` and
``lerobot-eval`` run as subprocesses (their output in a log file, signals passed on), a run
trained to N steps fresh or resumed, and what the project reads from and writes into a run
folder (the last checkpoint, the checkpoint after N steps, its steps, a phase's logged
metrics, a checkpoint published atomically)."""

from __future__ import annotations

import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path

from lerobot_imagine.signals import not_ignored

BIN = Path(sys.executable).parent
#: Where a checkpoint of the fast learner keeps its training phase's mean losses (``training_state/``).
PHASE_METRICS = "phase_metrics.json"


def run(cmd: list[str], log: Path) -> None:
    """Run a LeRobot command, its output into ``log``; fail with the log's tail."""
    log.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    with log.open("w") as out:
        code = wait_forwarding_signals(lambda: subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env))
    if code != 0:
        tail = log.read_text()[-3000:]
        raise RuntimeError(f"{Path(cmd[0]).name} failed with exit code {code} (log: {log}):\n{tail}")


FORWARDED = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
#: How often the waiting parent comes back to run a signal handler.
SIGNAL_POLL_SECONDS = 0.1


def wait_forwarding_signals(start: Callable[[], subprocess.Popen]) -> int:
    """Start the child (``start()``), wait for it and return its exit code.  SIGINT, SIGTERM
    or SIGHUP sent to this process alone (``kill``, ``timeout``) is passed on to the child
    (one sent to the whole process group, as Ctrl-C or a closed terminal does, reaches it
    twice); once the child has ended, this process gets the signal itself (its earlier
    handler runs: Ctrl-C raises ``KeyboardInterrupt``), so a stopped parent never leaves a
    LeRobot command running.  The handlers are in place before the child starts, so a
    signal that arrives while it is starting reaches it too.  A signal this process was
    started ignoring stays ignored, by the child too (``nohup`` ignores SIGHUP, a shell's
    background job SIGINT)."""
    if threading.current_thread() is not threading.main_thread():
        return start().wait()
    received: list[int] = []
    started: list[subprocess.Popen] = []

    def forward(signum, frame) -> None:
        received.append(signum)
        if started and started[0].poll() is None:
            started[0].send_signal(signum)

    previous = {sig: signal.signal(sig, forward) for sig in not_ignored(FORWARDED)}
    child = None
    try:
        child = start()
        started.append(child)
        if received:  # it came while the child was starting
            child.send_signal(received[0])
        # Wait in short slices: a signal the kernel hands to another thread of this process
        # (torch's, for one) does not interrupt a blocking wait, and Python runs its handler
        # only when the main thread comes back to the interpreter.
        while True:
            try:
                code = child.wait(timeout=SIGNAL_POLL_SECONDS)
                break
            except subprocess.TimeoutExpired:
                continue
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if child is not None and child.poll() is None:  # ending on an exception: take the child along
            child.kill()
            child.wait()
    if received:
        signal.raise_signal(received[0])
    return code


def checkpoint(run_dir: Path) -> Path:
    """The ``pretrained_model`` folder of a ``lerobot-train`` run's last checkpoint."""
    return run_dir / "checkpoints" / "last" / "pretrained_model"


def _checkpoint_step(checkpoint_dir: Path) -> int | None:
    """The step of a complete checkpoint folder (its weights, train config and training
    state written), None for anything else."""
    state = checkpoint_dir / "training_state" / "training_step.json"
    complete = state.is_file() and (checkpoint_dir / "pretrained_model" / "train_config.json").is_file()
    return int(json.loads(state.read_text())["step"]) if complete else None


def relink_last_checkpoint(run_dir: Path) -> None:
    """Point a run's ``checkpoints/last`` at its newest complete checkpoint when the link is
    missing (a copy without symlinks) or dangling (the newest checkpoint deleted).  A
    ``last`` that is a folder (a copy that followed the link) is renamed to its step, or to
    ``last.copied`` when that step's folder exists, since ``lerobot-train`` can only replace a
    link.  Nothing is deleted but a dangling link."""
    checkpoints = run_dir / "checkpoints"
    last = checkpoints / "last"
    if last.is_symlink() and _checkpoint_step(last) is not None:
        return
    if last.is_dir() and not last.is_symlink():
        step = _checkpoint_step(last)
        by_step = checkpoints / f"{step:06d}" if step is not None else None
        last.rename(by_step if by_step is not None and not by_step.exists() else checkpoints / "last.copied")
    numbered = [(step, d) for d in checkpoints.glob("[0-9]*") if (step := _checkpoint_step(d)) is not None]
    if last.is_symlink():
        last.unlink()
    if numbered:
        last.symlink_to(max(numbered)[1].name)


def set_aside(run_dir: Path, why: str, suffix: str) -> Path:
    """Move a run folder to ``<name>.<suffix>[N]``, the first such name that is free (nothing
    is deleted), saying ``why``; the new path."""
    aside = next(path for n in itertools.count()
                 if not (path := run_dir.with_name(f"{run_dir.name}.{suffix}{n or ''}")).exists())
    print(f"{run_dir} {why}; moved to {aside}", flush=True)
    run_dir.rename(aside)
    return aside


def trained_steps(run_dir: Path) -> int:
    """Optimizer steps in a ``lerobot-train`` run's last checkpoint (0 when it has none)."""
    return _checkpoint_step(run_dir / "checkpoints" / "last") or 0


def train_to(run_dir: Path, steps: int, fresh: list[str], located: list[str], log: Path) -> None:
    """Run ``lerobot-train`` until ``run_dir`` has ``steps`` optimizer steps: a fresh run with
    the ``fresh`` command, or the run continued from its last checkpoint with ``--resume``.
    ``located`` are the arguments naming where the run's inputs are now: both get them, so a
    copied or moved run trains on, and writes to, its own folder rather than where it was
    started.  A run killed before its first complete checkpoint can neither be resumed nor
    replaced by a fresh run (LeRobot refuses an existing folder): it is moved to
    ``<name>.incomplete[N]`` and started again."""
    done = trained_steps(run_dir)
    if done >= steps:
        return
    located = [*located, f"--output_dir={run_dir}", f"--steps={steps}"]
    if done == 0:
        if run_dir.exists():
            set_aside(run_dir, "holds no complete checkpoint", "incomplete")
        cmd = [*fresh, *located]
    else:
        cmd = [str(BIN / "lerobot-train"), f"--config_path={checkpoint(run_dir) / 'train_config.json'}",
               "--resume=true", *located]
    run(cmd, log)


_METRIC = re.compile(r"(\w+):(-?[0-9.]+(?:e[-+]?[0-9]+)?)(?=\s|$)")


def last_logged_metrics(log: Path) -> dict[str, float]:
    """The metrics of the last ``step:...`` line ``lerobot-train`` logged (empty if none)."""
    lines = [line for line in log.read_text().splitlines() if " step:" in line] if log.is_file() else []
    if not lines:
        return {}
    return {key: float(value) for key, value in _METRIC.findall(lines[-1].split(" step:", 1)[1])}


#: ``lerobot-eval``'s own first seed (``EvalPipelineConfig.seed``).
LEROBOT_EVAL_SEED = 1000


def lerobot_eval(policy: Path, task: str, image_size: int, episodes: int, out: Path, log: Path,
                 batch_size: int = 10, device: str = "cpu", episode_length: int | None = None,
                 seed: int = LEROBOT_EVAL_SEED, action_mode: str | None = None) -> dict:
    """``lerobot-eval`` of a checkpoint in the ``piper`` sim over the seeds ``seed``,
    ``seed + 1``, ... (an ``imagine_rl`` checkpoint acting in ``action_mode`` when given):
    successes and episodes."""
    length = [] if episode_length is None else [f"--env.episode_length={episode_length}"]
    length += [] if action_mode is None else [f"--policy.action_mode={action_mode}"]
    run([str(BIN / "lerobot-eval"), f"--policy.path={policy}", f"--policy.device={device}",
         "--env.type=piper", f"--env.task={task.removesuffix('-v0')}-v0", f"--env.observation_height={image_size}",
         f"--env.observation_width={image_size}", f"--eval.n_episodes={episodes}",
         f"--eval.batch_size={min(batch_size, episodes)}", f"--seed={seed}", f"--output_dir={out}", *length], log)
    metrics = json.loads((out / "eval_info.json").read_text())["per_task"][0]["metrics"]
    return {"successes": int(sum(metrics["successes"])), "episodes": len(metrics["successes"])}


def checkpoint_of(run_dir: Path, steps: int) -> Path:
    """The checkpoint folder of a run after ``steps`` gradient steps (LeRobot's naming)."""
    from lerobot.common.train_utils import get_step_checkpoint_dir

    return get_step_checkpoint_dir(Path(run_dir), max(steps, 1), steps)


def phase_metrics(checkpoint_dir: Path) -> dict[str, float]:
    """The mean losses of the training phase that ended in ``checkpoint_dir`` (empty if it
    does not record them)."""
    path = Path(checkpoint_dir) / "training_state" / PHASE_METRICS
    return json.loads(path.read_text()) if path.is_file() else {}


def _fsync(*paths: Path) -> None:
    for path in paths:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def publish_checkpoint(checkpoint_dir: Path, write) -> None:
    """``write(folder)`` into a hidden sibling of ``checkpoint_dir``, fsync it, then rename
    it to ``checkpoint_dir`` (a folder already there, from an earlier save at this step,
    is moved aside first and deleted after).  A failed write leaves the checkpoints as
    they were and raises an ``OSError`` naming the checkpoint."""
    partial = checkpoint_dir.with_name(f".{checkpoint_dir.name}.partial")
    replaced = checkpoint_dir.with_name(f".{checkpoint_dir.name}.replaced")
    for stale in (partial, replaced):
        shutil.rmtree(stale, ignore_errors=True)
    try:
        write(partial)
        _fsync(*sorted(partial.rglob("*"), reverse=True), partial)
    except BaseException as exc:
        shutil.rmtree(partial, ignore_errors=True)
        if isinstance(exc, Exception):
            free = shutil.disk_usage(checkpoint_dir.parent).free / 2**20
            raise OSError(f"Writing the checkpoint {checkpoint_dir} failed ({type(exc).__name__}: {exc}; "
                          f"{free:.0f} MiB free there); the earlier checkpoints and checkpoints/last are "
                          f"unchanged, so the run resumes from the last one.") from exc
        raise
    if checkpoint_dir.exists():
        checkpoint_dir.rename(replaced)
    partial.rename(checkpoint_dir)
    _fsync(checkpoint_dir.parent)
    shutil.rmtree(replaced, ignore_errors=True)
