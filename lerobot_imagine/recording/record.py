"""``lerobot-imagine record``: record PIPER episodes as a LeRobotDataset.

A thin command over LeRobot's recording machinery (its robot and teleoperator
factories, processors, feature aggregation, ``LeRobotDataset`` writer and video
encoding) for what the bare ``lerobot-record`` cannot express:

- the efforts get their own ``observation.torque`` column instead of being folded into
  ``observation.state`` (see :mod:`lerobot_imagine.recording.features`);
- an episode ends when the simulated task ends (success, severe failure, time-out), each
  with its own seed, and its outcome is stored per frame and per episode;
- unattended recording runs as fast as the machine allows; with a human teleoperator it
  keeps the dataset's frame rate;
- ``--keep=success`` keeps only successful episodes.

Example (100 clean expert demonstrations of one task)::

    lerobot-imagine record --robot.task=PressButton --teleop.type=piper_expert \\
        --dataset.repo_id=local/piper_press_button --dataset.root=data/press_button \\
        --dataset.num_episodes=100 --keep=success

An episode is written only once it is complete: an exception or Ctrl-C in the middle of
one leaves the dataset with every finished episode, loadable, and ``--resume=true``
appends to it (seeds continue after the last recorded one).  Ctrl-C takes effect at the
next control step, never inside a dataset write; a second Ctrl-C interrupts at once.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import numpy as np
from lerobot.configs.dataset import DatasetRecordConfig
from lerobot.datasets import LeRobotDataset, VideoEncodingManager

from lerobot.robots import make_robot_from_config
from lerobot.teleoperators import TeleoperatorConfig, make_teleoperator_from_config
from lerobot.utils.constants import ACTION, DEFAULT_FEATURES, HF_LEROBOT_HOME, OBS_STR
from lerobot.utils.feature_utils import build_dataset_frame
from tqdm import tqdm

from lerobot_imagine.robots import PiperSimConfig
from lerobot_imagine.teleoperators import PiperExpertConfig

from .features import check_observation, episode_outcomes, piper_dataset_features

KEEP_CHOICES = ("all", "success")


@dataclass
class PiperDatasetConfig(DatasetRecordConfig):
    """LeRobot's recording options, with defaults for unattended simulation: a local
    dataset under the exact name given, pushed only when asked."""

    num_episodes: int = 10
    push_to_hub: bool = False
    no_stamp: bool = True


class PushError(RuntimeError):
    """The hub push failed; the local dataset is complete."""


@dataclass
class PiperRecordConfig:
    robot: PiperSimConfig = field(default_factory=PiperSimConfig)
    #: ``piper_expert`` (unattended) or ``piper_keyboard`` (human), or any LeRobot teleoperator
    #: whose actions are the 14 ``<joint>.pos`` targets.
    teleop: TeleoperatorConfig = field(default_factory=PiperExpertConfig)
    #: LeRobot's dataset options (``--dataset.repo_id``, ``--dataset.root``,
    #: ``--dataset.num_episodes``, ``--dataset.push_to_hub``, ...).  ``episode_time_s`` caps
    #: an episode below the task's own time-out; ``single_task`` defaults to the task's
    #: instruction.
    dataset: PiperDatasetConfig = field(default_factory=PiperDatasetConfig)
    #: Append to the dataset at ``--dataset.root`` instead of creating it.
    resume: bool = False
    #: ``all``: keep every episode; ``success``: keep successful ones only.
    keep: str = "all"
    #: With ``keep=success``: give up after this many episodes (default 3 × num_episodes).
    max_attempts: int | None = None
    #: Keep the dataset's frame rate (default: yes for human teleoperators, no for piper_expert).
    realtime: bool | None = None

    def __post_init__(self):
        if self.keep not in KEEP_CHOICES:
            raise ValueError(f"--keep must be one of {KEEP_CHOICES}, got {self.keep!r}.")
        if not self.dataset.repo_id:
            raise ValueError("--dataset.repo_id is required (e.g. local/piper_press_button).")
        if self.dataset.fps != 30:
            raise ValueError(f"The PIPER simulator runs at 30 Hz; --dataset.fps must be 30, got {self.dataset.fps}.")
        if self.realtime is None:
            self.realtime = self.teleop.type != "piper_expert"
        if self.max_attempts is None:
            self.max_attempts = self.dataset.num_episodes * (3 if self.keep == "success" else 1)


def dataset_root(cfg: PiperRecordConfig) -> Path:
    return Path(cfg.dataset.root) if cfg.dataset.root else HF_LEROBOT_HOME / cfg.dataset.repo_id


def open_dataset(cfg: PiperRecordConfig, features: dict, robot_name: str) -> LeRobotDataset:
    root = dataset_root(cfg)
    writer_threads = cfg.dataset.num_image_writer_threads_per_camera * len(cfg.robot.camera_names)
    if cfg.resume:
        if not (root / "meta" / "info.json").exists():
            raise FileNotFoundError(f"Cannot resume: no dataset at {root}. Drop --resume to create one there.")
        dataset = LeRobotDataset.resume(
            cfg.dataset.repo_id, root=root, image_writer_threads=writer_threads,
            batch_encoding_size=cfg.dataset.video_encoding_batch_size,
        )
        recorded = {k: tuple(v["shape"]) for k, v in dataset.meta.features.items() if k not in DEFAULT_FEATURES}
        if recorded != {k: tuple(v["shape"]) for k, v in features.items()}:
            raise ValueError(
                f"The dataset at {root} was recorded with other features than this robot gives "
                f"(cameras or image size differ); record into a new --dataset.root."
            )
        return dataset
    if root.exists():
        raise FileExistsError(
            f"A dataset already exists at {root}. Use --resume=true to append to it, or choose another "
            f"--dataset.root / --dataset.repo_id; nothing was changed."
        )
    return LeRobotDataset.create(
        cfg.dataset.repo_id, cfg.dataset.fps, root=root, robot_type=robot_name, features=features,
        use_videos=cfg.dataset.video, image_writer_threads=writer_threads,
        batch_encoding_size=cfg.dataset.video_encoding_batch_size,
    )


class StopOnInterrupt:
    """Ctrl-C (SIGINT) asks the recorder to stop at its next control step instead of
    raising wherever the program happens to be (inside video encoding or a dataset write):
    the episode in progress is dropped, every finished one stays saved.  A second Ctrl-C
    interrupts at once."""

    requested = False

    def __enter__(self) -> StopOnInterrupt:
        self.requested, self._previous = False, None
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __exit__(self, *exc) -> bool:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
        return False


def record_episode(robot, teleop, features: dict, task: str, max_steps: int, realtime: bool,
                   stop: StopOnInterrupt | None = None) -> list[dict] | None:
    """Run one episode to its end and return its frames (nothing is written yet); None
    when ``stop`` was requested before the end."""
    frames = []
    period = 1.0 / 30
    for _ in range(max_steps):
        if stop is not None and stop.requested:
            return None
        start = time.perf_counter()
        observation = robot.get_observation()
        check_observation(observation, features)
        frame = build_dataset_frame(features, observation, prefix=OBS_STR)
        applied = robot.send_action(teleop.get_action())
        frame.update(build_dataset_frame(features, applied, prefix=ACTION))
        if not np.all(np.isfinite(frame[ACTION])):
            raise ValueError(f"The teleoperator sent NaN or inf joint targets: {frame[ACTION]}.")
        done = robot.episode_done
        frame["next.success"] = np.array([done and robot.outcome["is_success"]])
        frame["next.severe_failure"] = np.array([done and robot.outcome["is_severe_failure"]])
        frame["next.done"] = np.array([done])
        frame["task"] = task
        frames.append(frame)
        if done:
            break
        if realtime:
            time.sleep(max(0.0, period - (time.perf_counter() - start)))
    return frames


def record(cfg: PiperRecordConfig, robot=None, teleop=None) -> LeRobotDataset:
    """Record ``cfg.dataset.num_episodes`` episodes; ``robot`` / ``teleop`` default to the
    ones the config describes (pass your own objects to record from code)."""
    robot = robot or make_robot_from_config(cfg.robot)
    teleop = teleop or make_teleoperator_from_config(cfg.teleop)
    features = piper_dataset_features(robot, use_videos=cfg.dataset.video)
    dataset = open_dataset(cfg, features, robot.name)
    previous = episode_outcomes(dataset) if cfg.resume else []
    seed = max((row["seed"] for row in previous), default=cfg.robot.seed - 1) + 1
    saved = attempts = successes = 0
    teleop.connect()
    robot.connect()
    task = cfg.dataset.single_task or robot.task_description
    max_steps = min(robot.max_episode_steps, int(cfg.dataset.episode_time_s * cfg.dataset.fps))
    started = time.perf_counter()
    stop = StopOnInterrupt()
    try:
        with stop, VideoEncodingManager(dataset):
            progress = tqdm(total=cfg.dataset.num_episodes, desc=f"recording {cfg.robot.task}", unit="episode")
            while saved < cfg.dataset.num_episodes and attempts < cfg.max_attempts and not stop.requested:
                robot.reset(seed=seed)
                frames = record_episode(robot, teleop, features, task, max_steps, cfg.realtime, stop)
                if frames is None:
                    break
                attempts += 1
                success = bool(frames[-1]["next.success"][0])
                severe = bool(frames[-1]["next.severe_failure"][0])
                successes += success
                if cfg.keep == "success" and not success:
                    seed += 1
                    continue
                for frame in frames:
                    frame["episode.success"] = np.array([success])
                    frame["episode.severe_failure"] = np.array([severe])
                    frame["episode.seed"] = np.array([seed], dtype=np.int64)
                    dataset.add_frame(frame)
                dataset.save_episode()
                saved += 1
                seed += 1
                progress.update(1)
                progress.set_postfix(success=f"{successes}/{attempts}")
            progress.close()
    finally:
        robot.disconnect()
        teleop.disconnect()
        minutes = (time.perf_counter() - started) / 60
        print(
            f"{cfg.robot.task}: saved {saved} episode(s) ({successes}/{attempts} attempts succeeded) in "
            f"{minutes:.1f} min; dataset {dataset.repo_id} at {dataset.root} now has {dataset.meta.total_episodes} "
            f"episode(s)."
        )
    if stop.requested:
        raise KeyboardInterrupt
    if saved < cfg.dataset.num_episodes:
        logging.warning(f"Only {saved} of {cfg.dataset.num_episodes} episodes kept after {attempts} attempts.")
    if cfg.dataset.push_to_hub:
        push(dataset, cfg)
    return dataset


def push(dataset: LeRobotDataset, cfg: PiperRecordConfig) -> None:
    """Push through LeRobot; the local dataset is complete before this is tried."""
    try:
        dataset.push_to_hub(tags=cfg.dataset.tags, private=cfg.dataset.private)
    except Exception as exc:
        raise PushError(
            f"Could not push {dataset.repo_id} to the hub ({type(exc).__name__}: {exc}). The local dataset at "
            f"{dataset.root} is complete and untouched; push it later with LeRobotDataset(...).push_to_hub()."
        ) from exc


def main() -> None:
    logging.basicConfig(level=logging.WARNING)
    cfg = draccus.parse(config_class=PiperRecordConfig)
    try:
        record(cfg)
    except KeyboardInterrupt:
        print("Interrupted: every finished episode is saved; --resume=true appends more.")
        raise SystemExit(130) from None
    except PushError as exc:
        print(exc)
        raise SystemExit(1) from None
