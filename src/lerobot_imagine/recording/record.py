"""The recorder behind ``lerobot-imagine record`` (:mod:`lerobot_imagine.commands.record`):
record PIPER episodes as a LeRobotDataset.

A thin layer over LeRobot's recording machinery (its robot and teleoperator
factories, processors, feature aggregation, ``LeRobotDataset`` writer and video
encoding) for what the bare ``lerobot-record`` cannot express:

- the efforts get their own ``observation.torque`` column instead of being folded into
  ``observation.state`` (see :mod:`lerobot_imagine.recording.features`);
- an episode ends when the simulated task ends (success, severe failure, time-out), each
  with its own seed, or on the real robot when the operator marks it, the effort stop
  fires or it times out; its outcome is stored per frame and per episode;
- unattended recording runs as fast as the machine allows; with a human teleoperator it
  keeps the dataset's frame rate;
- ``--keep=success`` keeps only successful episodes;
- the scripted expert records as the operator profile ``--teleop.operator`` names, stored
  with each episode's outcome (``episode.operator``).

Example (100 clean expert demonstrations of one task)::

    lerobot-imagine record --robot.task=PressButton --teleop.type=piper_expert \\
        --dataset.repo_id=local/piper_press_button --dataset.root=data/press_button \\
        --dataset.num_episodes=100 --keep=success

On the real dual-arm PIPER (``--robot.type=piper``, two leader arms as the teleoperator;
the operator ends an episode with s / f / x and Enter, or it times out)::

    lerobot-imagine record --robot.type=piper --robot.left_can=can_left --robot.right_can=can_right \
        --robot.cameras='{...}' --teleop.type=piper_leader --robot.task=PressButton \
        --dataset.repo_id=local/piper_real_press --dataset.root=data/real_press --dataset.num_episodes=20

A stale arm or leader (a dropped CAN bus) ends the command with a clear error; the episode
in progress is dropped, as below.

An episode joins the dataset only once it is complete, atomically
(:mod:`lerobot_imagine.recording.episode_store`): an exception, Ctrl-C, SIGTERM, SIGHUP,
SIGKILL, a full disk or a power cut in the middle of one leaves the dataset with every
finished episode, loadable, and ``--resume=true`` appends to it (seeds continue after the
last recorded one).  Ctrl-C, SIGTERM and SIGHUP take effect at the next control step,
never inside a dataset write; a second one interrupts at once.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import closing
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
from lerobot.configs.dataset import DatasetRecordConfig
from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.robots import RobotConfig, make_robot_from_config
from lerobot.teleoperators import TeleoperatorConfig, make_teleoperator_from_config
from lerobot.utils.constants import ACTION, DEFAULT_FEATURES, HF_LEROBOT_HOME, OBS_STR
from lerobot.utils.feature_utils import build_dataset_frame
from tqdm import tqdm

from lerobot_imagine.dataset_keys import (
    DONE,
    EPISODE_OPERATOR,
    EPISODE_SEED,
    EPISODE_SEVERE_FAILURE,
    EPISODE_SUCCESS,
    SEVERE_FAILURE,
    SUCCESS,
)
from lerobot_imagine.envs import make_task
from lerobot_imagine.envs.operators import NO_PROFILE, operator_number
from lerobot_imagine.robots import PiperSimConfig
from lerobot_imagine.signals import not_ignored
from lerobot_imagine.teleoperators import PiperExpertConfig

from .episode_store import EpisodeStore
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


class NothingRecorded(RuntimeError):
    """No episode was kept, so no dataset was written."""


@dataclass
class PiperRecordConfig:
    #: ``piper_sim`` (the default) or ``piper`` (the real dual arm; ``--robot.type=piper``).
    robot: RobotConfig = field(default_factory=PiperSimConfig)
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
        if self.dataset.num_episodes < 1:
            raise ValueError(f"--dataset.num_episodes must be at least 1, got {self.dataset.num_episodes}.")
        if not self.dataset.episode_time_s * self.dataset.fps >= 1:
            raise ValueError(f"--dataset.episode_time_s must last at least one control step (1/30 s), "
                             f"got {self.dataset.episode_time_s}.")
        if self.dataset.video_encoding_batch_size != 1:
            raise ValueError(f"Each episode's videos are encoded as it is saved, so that a kill loses no finished "
                             f"episode; --dataset.video_encoding_batch_size must be 1, got "
                             f"{self.dataset.video_encoding_batch_size}.")
        if isinstance(self.teleop, PiperExpertConfig) and isinstance(self.robot, PiperSimConfig):
            make_task(self.robot.task).check_expert_options(self.teleop.expert_options())
        if self.realtime is None:
            self.realtime = self.teleop.type != "piper_expert"
        if self.max_attempts is None:
            self.max_attempts = self.dataset.num_episodes * (3 if self.keep == "success" else 1)
        if self.max_attempts < 1:
            raise ValueError(f"--max_attempts must be at least 1, got {self.max_attempts}.")


def recorded_operator(cfg: PiperRecordConfig) -> int:
    """What each episode stores as its operator (``episode.operator``): the scripted
    expert's profile's number, or ``NO_PROFILE`` for any other teleoperator."""
    return operator_number(cfg.teleop.operator) if isinstance(cfg.teleop, PiperExpertConfig) else NO_PROFILE


def dataset_root(cfg: PiperRecordConfig) -> Path:
    return Path(cfg.dataset.root) if cfg.dataset.root else HF_LEROBOT_HOME / cfg.dataset.repo_id


def open_store(cfg: PiperRecordConfig, features: dict) -> EpisodeStore:
    """The dataset to record into: refused when ``--resume`` does not match what is on disk
    (nothing is created on disk until the first episode is complete)."""
    root = dataset_root(cfg)
    store = EpisodeStore(root, cfg.dataset.repo_id)
    try:
        if cfg.resume:
            if not store.total_episodes:
                raise FileNotFoundError(f"Cannot resume: no dataset at {root}. Drop --resume to create one there.")
            meta = LeRobotDatasetMetadata(cfg.dataset.repo_id, root=root)
            recorded = {k: tuple(v["shape"]) for k, v in meta.features.items() if k not in DEFAULT_FEATURES}
            wanted = {k: tuple(v["shape"]) for k, v in features.items()}
            if recorded != wanted:
                differ = sorted(k for k in recorded.keys() | wanted.keys() if recorded.get(k) != wanted.get(k))
                raise ValueError(
                    f"The dataset at {root} was recorded with other features than this robot gives: "
                    + "; ".join(f"{k} is {recorded.get(k, 'absent')} there, {wanted.get(k, 'absent')} now"
                                for k in differ)
                    + ". Record with the dataset's cameras and image size, or into a new --dataset.root."
                )
        elif root.exists():
            raise FileExistsError(
                f"A dataset already exists at {root}. Use --resume=true to append to it, or choose another "
                f"--dataset.root / --dataset.repo_id; nothing was changed."
            )
    except BaseException:
        store.close()
        raise
    return store


class Stopped(KeyboardInterrupt):
    """Recording stopped by a signal (``signum``) at a control step; finished episodes are saved."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class StopOnSignals:
    """Ctrl-C (SIGINT), SIGTERM (``kill``, ``timeout``, a container stop) and SIGHUP (a
    closed terminal) ask the recorder to stop at its next control step instead of ending
    the program wherever it is (inside video encoding or a dataset write): the episode in
    progress is dropped, every finished one stays saved.  A second signal interrupts at
    once (the episode being written is then dropped by the next run); with
    ``at_once=True`` the first one does (a parent whose child process records).  A signal
    the process was started ignoring (``nohup``'s SIGHUP) stays ignored."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

    def __init__(self, at_once: bool = False):
        self.at_once, self.signum = at_once, None

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def __enter__(self) -> StopOnSignals:
        self.signum, self._previous = None, {}
        if threading.current_thread() is threading.main_thread():
            self._previous = {sig: signal.signal(sig, self._handle) for sig in not_ignored(self.SIGNALS)}
        return self

    def _handle(self, signum, frame) -> None:
        if self.requested or self.at_once:
            raise Stopped(signum)
        self.signum = signum

    def __exit__(self, *exc) -> bool:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        return False


def record_step(robot, teleop, features: dict, task: str, human=None) -> dict:
    """One control step as a dataset frame: the robot's observation, the teleoperator's
    action as the robot applied it, and what the step led to (``next.*``).  ``human``: a
    person's success / failure keys, which end the episode when pressed."""
    observation = robot.get_observation()
    check_observation(observation, features)
    frame = build_dataset_frame(features, observation, prefix=OBS_STR)
    applied = robot.send_action(teleop.get_action())
    marked = human.take() if human is not None else None
    if marked is not None:
        robot.end_episode(marked)
    frame.update(build_dataset_frame(features, applied, prefix=ACTION))
    if not np.all(np.isfinite(frame[ACTION])):
        raise ValueError(f"The teleoperator sent NaN or inf joint targets: {frame[ACTION]}.")
    done = robot.episode_done
    frame[SUCCESS] = np.array([done and robot.outcome["is_success"]])
    frame[SEVERE_FAILURE] = np.array([done and robot.outcome["is_severe_failure"]])
    frame[DONE] = np.array([done])
    frame["task"] = task
    return frame


def record_episode(robot, teleop, features: dict, task: str, max_steps: int, realtime: bool,
                   stop: StopOnSignals | None = None) -> list[dict] | None:
    """Run one episode to its end and return its frames (nothing is written yet); None
    when ``stop`` was requested before the end."""
    frames = []
    period = 1.0 / 30
    human = getattr(teleop, "human_outcome", None)  # a person's success / failure keys (piper_leader)
    if human is not None:
        human.clear()
    for _ in range(max_steps):
        if stop is not None and stop.requested:
            return None
        start = time.perf_counter()
        frames.append(record_step(robot, teleop, features, task, human))
        if frames[-1][DONE][0]:
            break
        if realtime:
            time.sleep(max(0.0, period - (time.perf_counter() - start)))
    return frames


def max_episode_steps(cfg: PiperRecordConfig, task_steps: int) -> int:
    """An episode's length limit: the task's own time-out, or ``--dataset.episode_time_s`` if shorter."""
    return min(task_steps, int(cfg.dataset.episode_time_s * cfg.dataset.fps))


#: ``(cfg, features, seeds, stop) -> (seed, frames), ...``: the recorded episodes of
#: ``seeds``, in that order, ending early once ``stop`` is requested.
EpisodeSource = Callable[[PiperRecordConfig, dict, range, StopOnSignals], Iterator[tuple[int, list[dict]]]]


def one_robot_episodes(robot, teleop, cfg: PiperRecordConfig, features: dict, seeds: range,
                       stop: StopOnSignals) -> Iterator[tuple[int, list[dict]]]:
    """The :data:`EpisodeSource` of one robot and its teleoperator, one episode after another."""
    teleop.connect()
    robot.connect()
    task = cfg.dataset.single_task or robot.task_description
    max_steps = max_episode_steps(cfg, robot.max_episode_steps)
    for seed in seeds:
        if stop.requested:
            return
        robot.reset(seed=seed)
        frames = record_episode(robot, teleop, features, task, max_steps, cfg.realtime, stop)
        if frames is None:
            return
        yield seed, frames


def record(cfg: PiperRecordConfig, robot=None, teleop=None, episodes: EpisodeSource | None = None) -> LeRobotDataset:
    """Record ``cfg.dataset.num_episodes`` episodes; ``robot`` / ``teleop`` default to the
    ones the config describes (pass your own objects to record from code), ``episodes`` to
    theirs one after another (:func:`one_robot_episodes`; ``record-demos --workers=N`` passes
    N sim workers).  Returns the dataset, read back from disk."""
    robot = robot or make_robot_from_config(cfg.robot)
    teleop = teleop or make_teleoperator_from_config(cfg.teleop)
    episodes = episodes or partial(one_robot_episodes, robot, teleop)
    features = piper_dataset_features(robot, use_videos=cfg.dataset.video)
    store = open_store(cfg, features)
    previous = episode_outcomes(store) if cfg.resume else []
    first_seed = max((row["seed"] for row in previous), default=cfg.robot.seed - 1) + 1
    saved = attempts = successes = 0
    writer_threads = cfg.dataset.num_image_writer_threads_per_camera * len(cfg.robot.camera_names)
    started = time.perf_counter()
    stop = StopOnSignals()
    try:
        with stop, closing(episodes(cfg, features, range(first_seed, first_seed + cfg.max_attempts), stop)) as run:
            progress = tqdm(total=cfg.dataset.num_episodes, desc=f"recording {cfg.robot.task}", unit="episode")
            for seed, frames in run:
                attempts += 1
                success = bool(frames[-1][SUCCESS][0])
                severe = bool(frames[-1][SEVERE_FAILURE][0])
                successes += success
                if cfg.keep == "success" and not success:
                    continue
                outcome = {EPISODE_SUCCESS: np.array([success]), EPISODE_SEVERE_FAILURE: np.array([severe]),
                           EPISODE_SEED: np.array([seed], dtype=np.int64),
                           EPISODE_OPERATOR: np.array([recorded_operator(cfg)], dtype=np.int64)}
                store.append([{**frame, **outcome} for frame in frames], cfg.dataset.fps, features, robot.name,
                             cfg.dataset.video, writer_threads)
                saved += 1
                progress.update(1)
                progress.set_postfix(success=f"{successes}/{attempts}")
                if saved == cfg.dataset.num_episodes:
                    break
            progress.close()
    finally:
        store.close()
        if robot.is_connected:
            robot.disconnect()
        if teleop.is_connected:
            teleop.disconnect()
        minutes = (time.perf_counter() - started) / 60
        print(
            f"{cfg.robot.task}: saved {saved} episode(s) ({successes}/{attempts} attempts succeeded) in "
            f"{minutes:.1f} min; dataset {cfg.dataset.repo_id} at {store.root} now has {store.total_episodes} "
            f"episode(s).", flush=True,
        )
    if stop.requested:
        raise Stopped(stop.signum)
    if not store.total_episodes:
        raise NothingRecorded(
            f"No episode was kept after {attempts} attempt(s) (--keep={cfg.keep}, --max_attempts={cfg.max_attempts}); "
            f"nothing was written at {store.root}."
        )
    if saved < cfg.dataset.num_episodes:
        logging.warning(f"Only {saved} of {cfg.dataset.num_episodes} episodes kept after {attempts} attempts.")
    dataset = store.load(video_backend="pyav")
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
