"""The replay buffer: two LeRobotDatasets written as episodes finish.

``<root>/frames``: every observation of an episode, in the recording layout (cameras,
state, torque, action, outcome flags), so ``lerobot-train --policy.type=vtlwm`` trains on
it and ``lerobot-imagine prepare-buffer`` encodes every frame once.  Unlike a
recording it ends with the final observation (its action repeats the last one and is
never used: no frame follows it), so the observation after every query is a frame.

``<root>/transitions``: one row per VLA query (paper Algorithm 1):

| key | shape | what |
|---|---|---|
| ``observation.images.<camera>``, ``observation.state``, ``observation.torque`` | | o_t |
| ``observation.next.images.<camera>``, ``observation.next.state``, ``observation.next.torque`` | | o_{t+1} |
| ``noise`` | latent shape | w_t, the actor's latent |
| ``action`` | (H_a, A) | ā_t = π0(o_t, w_t), of which the first ``query.steps`` ran |
| ``next.reward`` | (1,) | the query's reward r_t |
| ``next.done`` | (1,) bool | the query ended the episode in an absorbing state (success or severe failure): no bootstrap |
| ``next.truncated`` | (1,) bool | the episode timed out after this query (it still bootstraps) |
| ``next.success``, ``next.severe_failure`` | (1,) bool | |
| ``query.frame`` | (1,) int64 | the row of o_t in ``frames`` (for the world model's history) |
| ``query.steps`` | (1,) int64 | control steps executed (H_q, fewer at the end) |

Each dataset grows through an :class:`~lerobot_imagine.recording.episode_store.EpisodeStore`
(the recorder's): a finished episode is staged beside each dataset and fsynced (frames,
then transitions), and only once both are complete are they published by renames
(``meta/info.json`` last, frames first).  A kill, a full disk or a power cut therefore
loses at most the episode in progress: the next ``ReplayBuffer.open`` drops an episode
staged for the frames only, finishes publishing one staged for both, and (for buffers
written before this layout) drops an episode published to the frames only.  A failed
write raises :class:`BufferWriteError`, naming the dataset, the error and the free space.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
from lerobot.datasets import LeRobotDataset
from lerobot.datasets.dataset_tools import delete_episodes
from lerobot.datasets.io_utils import load_info
from lerobot.utils.constants import DEFAULT_FEATURES

from lerobot_imagine.dataset_keys import (
    DONE,
    EPISODE_SEED,
    EPISODE_SEVERE_FAILURE,
    EPISODE_SUCCESS,
    LATENT,
    OBS_TORQUE,
    REWARD,
    SEVERE_FAILURE,
    SUCCESS,
    TRUNCATED,
    next_observation_key,
)
from lerobot_imagine.envs.piper_env import JOINT_NAMES, TORQUE_NAMES
from lerobot_imagine.envs.scene import CONTROL_HZ
from lerobot_imagine.recording.episode_store import INFO, EpisodeStore, total_episodes
from lerobot_imagine.recording.features import OUTCOME_FEATURES

from .collect import CollectedEpisode


def _identity(key: str) -> str:
    return key


def _observation_features(cameras: list[str], image_shape: tuple[int, int, int], key=_identity) -> dict:
    """o_t's columns, or o_{t+1}'s with ``key=next_observation_key``."""
    features = {key(f"observation.images.{c}"): {"dtype": "image", "shape": image_shape,
                                                  "names": ["height", "width", "channels"]} for c in cameras}
    features[key("observation.state")] = {"dtype": "float32", "shape": (14,),
                                          "names": [f"{j}.pos" for j in JOINT_NAMES]}
    features[key(OBS_TORQUE)] = {"dtype": "float32", "shape": (14,), "names": list(TORQUE_NAMES)}
    return features


def _flag(dtype: str = "bool") -> dict:
    return {"dtype": dtype, "shape": (1,), "names": None}


def frame_features(cameras: list[str], image_shape: tuple[int, int, int]) -> dict:
    return {
        **_observation_features(cameras, image_shape),
        "action": {"dtype": "float32", "shape": (14,), "names": [f"{j}.pos" for j in JOINT_NAMES]},
        **OUTCOME_FEATURES,
    }


def transition_features(cameras: list[str], image_shape: tuple[int, int, int], latent_shape: tuple[int, ...],
                        chunk_shape: tuple[int, int]) -> dict:
    return {
        **_observation_features(cameras, image_shape),
        **_observation_features(cameras, image_shape, next_observation_key),
        LATENT: {"dtype": "float32", "shape": tuple(latent_shape), "names": None},
        "action": {"dtype": "float32", "shape": tuple(chunk_shape), "names": None},
        REWARD: _flag("float32"), DONE: _flag(), TRUNCATED: _flag(), SUCCESS: _flag(), SEVERE_FAILURE: _flag(),
        "query.frame": _flag("int64"), "query.steps": _flag("int64"),
    }


def _observation_row(observation: dict, key=_identity) -> dict:
    row = {key(f"observation.images.{c}"): image for c, image in observation.get("pixels", {}).items()}
    row[key("observation.state")] = np.asarray(observation["agent_pos"], dtype=np.float32)
    row[key(OBS_TORQUE)] = np.asarray(observation["torque"], dtype=np.float32)
    return row


def transition_episodes(root: str | Path, repo_prefix: str = "local/buffer") -> tuple[LeRobotDataset, dict[int, dict]]:
    """The buffer's transitions, and per episode (in order): its transition ``rows``, its
    ``return`` (sum of query rewards) and whether it ``success``-ed."""
    transitions = LeRobotDataset(f"{repo_prefix}_transitions", root=Path(root) / "transitions")
    table = transitions.hf_dataset.select_columns(["episode_index", REWARD, SUCCESS])
    episodes: dict[int, dict] = {}
    for row, (index, reward, success) in enumerate(zip(table["episode_index"], table[REWARD],
                                                       table[SUCCESS], strict=True)):
        episode = episodes.setdefault(int(index), {"rows": [], "return": 0.0, "success": False})
        episode["rows"].append(row)
        episode["return"] += float(torch.as_tensor(reward).reshape(-1)[0])
        episode["success"] |= bool(torch.as_tensor(success).reshape(-1)[0])
    return transitions, dict(sorted(episodes.items()))


def _drop_unpaired_episode(root: Path, repo_prefix: str) -> None:
    """A run killed between writing an episode's frames and its transitions leaves one
    episode of frames too many: remove it, so both streams hold the same episodes."""
    frames, transitions = total_episodes(root / "frames"), total_episodes(root / "transitions")
    if frames == transitions:
        return
    if frames != transitions + 1:
        raise ValueError(f"The buffer at {root} holds {frames} episodes of frames but {transitions} of "
                         f"transitions; it was not written by ReplayBuffer.")
    if transitions == 0:
        shutil.rmtree(root / "frames")
        return
    repaired = root / "frames.repaired"
    shutil.rmtree(repaired, ignore_errors=True)
    dataset = LeRobotDataset(f"{repo_prefix}_frames", root=root / "frames")
    delete_episodes(dataset, [frames - 1], output_dir=repaired, repo_id=f"{repo_prefix}_frames")
    shutil.rmtree(root / "frames")
    repaired.rename(root / "frames")


class BufferWriteError(OSError):
    """Writing an episode to the replay buffer failed (a full disk, most often); every
    finished episode before it is kept."""


class Stream:
    """One of the buffer's datasets as it is on disk: ``meta`` (its ``features``,
    ``total_episodes``, ``total_frames``, ``fps``, ``root`` and ``repo_id``, read from
    ``meta/info.json``; before the first episode the features and no episode), and
    :meth:`load` for the full ``LeRobotDataset``.

    ``meta`` is re-read after every added episode, so it comes from ``info.json`` alone:
    LeRobot's ``LeRobotDatasetMetadata`` also loads the episodes' table through ``datasets``,
    which cost about a second of each episode's write (4.4–5.0 s against 5.0–6.4 s per
    300-frame episode, measured on busy cores)."""

    def __init__(self, root: Path, repo_id: str, features: dict):
        self.root, self.repo_id, self.features = root, repo_id, features
        self.refresh()

    def refresh(self) -> None:
        info = load_info(self.root) if (self.root / INFO).is_file() else None
        if info is not None and info.total_episodes:
            self.meta = SimpleNamespace(features=info.features, total_episodes=info.total_episodes,
                                        total_frames=info.total_frames, fps=info.fps, root=self.root,
                                        repo_id=self.repo_id)
        else:
            self.meta = SimpleNamespace(features={**self.features, **DEFAULT_FEATURES}, total_episodes=0,
                                        total_frames=0, fps=CONTROL_HZ, root=self.root, repo_id=self.repo_id)

    def load(self, **kwargs) -> LeRobotDataset:
        return LeRobotDataset(self.repo_id, root=self.root, **kwargs)


def _free_space(path: Path) -> str:
    while not path.exists():
        path = path.parent
    return f"{shutil.disk_usage(path).free / 2**20:.0f} MiB free there"


class ReplayBuffer:
    """``ReplayBuffer.open(root, ...)`` creates the two datasets or appends to them; it
    holds their locks until :meth:`close`."""

    def __init__(self, root: Path, stores: dict[str, EpisodeStore], streams: dict[str, Stream]):
        self.root, self._stores, self._streams = root, stores, streams

    @property
    def frames(self) -> Stream:
        return self._streams["frames"]

    @property
    def transitions(self) -> Stream:
        return self._streams["transitions"]

    @classmethod
    def open(cls, root: str | Path, cameras: list[str], image_shape: tuple[int, int, int],
             latent_shape: tuple[int, ...], chunk_shape: tuple[int, int], repo_prefix: str = "local/buffer"):
        root = Path(root)
        specs = {"frames": frame_features(cameras, image_shape),
                 "transitions": transition_features(cameras, image_shape, latent_shape, chunk_shape)}
        stores: dict[str, EpisodeStore] = {}
        try:
            for name in specs:
                stores[name] = EpisodeStore(root / name, f"{repo_prefix}_{name}", recover=False)
            # An episode staged for the frames only was never finished: drop it.  One staged
            # for both is complete: publish it, frames first (the order of add).
            if stores["frames"].staged and not stores["transitions"].staged:
                stores["frames"].discard()
            for store in stores.values():
                store.recover()
            _drop_unpaired_episode(root, repo_prefix)
            streams = {}
            for name, features in specs.items():
                path = root / name
                streams[name] = Stream(path, f"{repo_prefix}_{name}", features)
                if streams[name].meta.total_episodes:
                    stored = {k: tuple(v["shape"]) for k, v in streams[name].meta.features.items() if k in features}
                    wanted = {k: tuple(v["shape"]) for k, v in features.items()}
                    if stored != wanted:
                        raise ValueError(f"The buffer at {path} holds other features (cameras, image size, noise "
                                         f"or chunk shape differ); use another root.")
        except BaseException:
            for store in stores.values():
                store.close()
            raise
        return cls(root, stores, streams)

    def add(self, episode: CollectedEpisode, seed: int, task: str) -> None:
        """Write one finished episode to both datasets and make it durable (staged and
        fsynced in both, then published, frames first)."""
        if not episode.queries:
            raise ValueError("An episode with no query cannot be stored.")
        first_frame = self.frames.meta.total_frames
        rows = {"frames": self._frame_rows(episode, seed, task),
                "transitions": self._transition_rows(episode, first_frame, task)}
        for name, store in self._stores.items():
            try:
                store.stage(rows[name], CONTROL_HZ, self._streams[name].features, "piper_sim", use_videos=False)
            except Exception as exc:
                self._stores["frames"].discard()
                raise BufferWriteError(
                    f"Writing episode {self.frames.meta.total_episodes} of the replay buffer to {store.root} failed "
                    f"({type(exc).__name__}: {exc}; {_free_space(store.root)}). The "
                    f"{self.frames.meta.total_episodes} finished episode(s) before it are kept; free some space "
                    f"(or move {self.root.parent} to a larger disk) and resume."
                ) from exc
        for name, store in self._stores.items():
            store.publish()
            self._streams[name].refresh()

    @staticmethod
    def _frame_rows(episode: CollectedEpisode, seed: int, task: str) -> list[dict]:
        outcome = {EPISODE_SUCCESS: np.array([episode.success]),
                   EPISODE_SEVERE_FAILURE: np.array([episode.severe_failure]),
                   EPISODE_SEED: np.array([seed], dtype=np.int64)}
        final = {**episode.frames[-1], "observation": episode.final_observation}
        return [{
            **_observation_row(frame["observation"]), "action": np.asarray(frame["action"], dtype=np.float32),
            SUCCESS: np.array([frame["success"]]), SEVERE_FAILURE: np.array([frame["severe_failure"]]),
            DONE: np.array([frame["done"]]), **outcome, "task": task,
        } for frame in [*episode.frames, final]]

    @staticmethod
    def _transition_rows(episode: CollectedEpisode, first_frame: int, task: str) -> list[dict]:
        rows = []
        for i, query in enumerate(episode.queries):
            following = episode.queries[i + 1]["frame_index"] if i + 1 < len(episode.queries) else None
            next_observation = (episode.frames[following]["observation"] if following is not None
                                else episode.final_observation)
            rows.append({
                **_observation_row(episode.frames[query["frame_index"]]["observation"]),
                **_observation_row(next_observation, next_observation_key),
                LATENT: query["latent"].numpy().astype(np.float32), "action": query["chunk"].numpy().astype(np.float32),
                REWARD: np.array([query["reward"]], dtype=np.float32),
                DONE: np.array([query["terminal"]]), TRUNCATED: np.array([query["truncated"]]),
                SUCCESS: np.array([query["success"]]), SEVERE_FAILURE: np.array([query["severe_failure"]]),
                "query.frame": np.array([first_frame + query["frame_index"]], dtype=np.int64),
                "query.steps": np.array([query["steps"]], dtype=np.int64), "task": task,
            })
        return rows

    def close(self) -> None:
        """Release the datasets' locks (every added episode is already on disk)."""
        for store in self._stores.values():
            store.close()
