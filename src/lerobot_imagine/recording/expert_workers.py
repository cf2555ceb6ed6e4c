"""Expert demonstrations recorded on N sim workers at once (``record-demos --workers=N``).

Each worker is a process of gymnasium's ``AsyncVectorEnv`` holding an
:class:`ExpertRecordingEnv`: a ``piper_sim`` robot driven by the ``piper_expert``
teleoperator, which records every control step with the one-robot recorder's own
:func:`~lerobot_imagine.recording.record.record_step`, so a frame from a worker is the frame
one robot records for the same seed.  :func:`expert_episodes_in_parallel` is the
:data:`~lerobot_imagine.recording.record.EpisodeSource` that
:func:`~lerobot_imagine.recording.record.record` writes from: whole episodes in seed order,
through :func:`lerobot_imagine.envs.sim_workers.episodes_in_seed_order`.

A killed worker loses only its episode in flight, which is run again; the surviving workers
start their seeds again from the beginning as well (the expert and the simulator are
deterministic, so they record the same frames).
"""

from __future__ import annotations

from collections.abc import Iterator
from functools import partial

import gymnasium as gym
import numpy as np
from lerobot.robots import make_robot_from_config
from lerobot.teleoperators import make_teleoperator_from_config

from lerobot_imagine.dataset_keys import DONE
from lerobot_imagine.envs.sim_workers import WorkerSlot, episodes_in_seed_order, make_worker_envs

from .features import EPISODE_KEYS, piper_dataset_features
from .record import PiperRecordConfig, StopOnSignals, max_episode_steps, record_step


def frame_space(features: dict[str, dict]) -> gym.spaces.Dict:
    """The gym space of one recorded frame without its task string and episode columns:
    camera images, the float vectors and the ``next.*`` flags."""
    episode_columns = set(EPISODE_KEYS.values())
    spaces = {}
    for key, ft in features.items():
        if key in episode_columns:
            continue
        if ft["dtype"] in ("image", "video"):
            spaces[key] = gym.spaces.Box(0, 255, tuple(ft["shape"]), np.uint8)
        elif ft["dtype"] == "float32":
            spaces[key] = gym.spaces.Box(-np.inf, np.inf, tuple(ft["shape"]), np.float32)
        elif ft["dtype"] == "bool":
            spaces[key] = gym.spaces.Box(0, 1, tuple(ft["shape"]), np.bool_)
        else:
            raise ValueError(f"Feature {key} has dtype {ft['dtype']!r}; a sim worker sends image, video, float32 "
                             f"and bool features only.")
    return gym.spaces.Dict(spaces)


class ExpertRecordingEnv(gym.Env):
    """One sim worker: ``reset(seed=s)`` starts seed s's episode, each ``step`` records one
    control step of the expert and returns its frame as the observation (the action is
    ignored), ``terminated`` once the task ended and ``truncated`` at the episode's length
    limit.  A worker with no episode in flight returns an empty frame."""

    action_space = gym.spaces.Discrete(1)

    def __init__(self, cfg: PiperRecordConfig):
        self.robot = make_robot_from_config(cfg.robot)
        self.teleop = make_teleoperator_from_config(cfg.teleop)
        self.features = piper_dataset_features(self.robot, use_videos=cfg.dataset.video)
        self.observation_space = frame_space(self.features)
        self.teleop.connect()
        self.robot.connect()
        self.task_description = cfg.dataset.single_task or self.robot.task_description
        self.max_steps = max_episode_steps(cfg, self.robot.max_episode_steps)
        self.steps = None

    def empty_frame(self) -> dict:
        return {key: np.zeros(space.shape, space.dtype) for key, space in self.observation_space.items()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is None:
            raise ValueError("An expert recording worker records a given seed's episode; reset(seed=...) needs one.")
        self.robot.reset(seed=seed)
        self.steps = 0
        return self.empty_frame(), {}

    def step(self, action):
        if self.steps is None:
            return self.empty_frame(), 0.0, True, False, {}
        frame = record_step(self.robot, self.teleop, self.features, self.task_description)
        del frame["task"]
        self.steps += 1
        terminated = bool(frame[DONE][0])
        truncated = not terminated and self.steps >= self.max_steps
        if terminated or truncated:
            self.steps = None
        return frame, 0.0, terminated, truncated, {}

    def close(self) -> None:
        if self.robot.is_connected:
            self.robot.disconnect()
        if self.teleop.is_connected:
            self.teleop.disconnect()


def expert_episodes_in_parallel(workers: int, cfg: PiperRecordConfig, features: dict, seeds: range,
                                stop: StopOnSignals) -> Iterator[tuple[int, list[dict]]]:
    """The :data:`~lerobot_imagine.recording.record.EpisodeSource` of ``workers`` sim
    workers, each an :class:`ExpertRecordingEnv` of ``cfg``: ``(seed, frames)`` in seed
    order, ending at the next control step once ``stop`` is requested."""
    make_env = partial(ExpertRecordingEnv, cfg)
    task = None

    def advance(envs, slots: list[WorkerSlot]) -> list[int]:
        nonlocal task
        task = task or envs.get_attr("task_description")[0]
        frames, _, terminated, truncated, _ = envs.step(np.zeros(envs.num_envs, dtype=np.int64))
        ended = []
        for i, slot in enumerate(slots):
            if slot.seed is None:
                continue
            slot.episode.append({**{key: np.array(batch[i]) for key, batch in frames.items()}, "task": task})
            if terminated[i] or truncated[i]:
                ended.append(i)
        return ended

    yield from episodes_in_seed_order(lambda: make_worker_envs(make_env, workers), seeds, list, advance,
                                      carry_over=lambda slot: WorkerSlot(seed=slot.seed, episode=[]),
                                      stop=lambda: stop.requested)
