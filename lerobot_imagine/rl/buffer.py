"""The replay buffer: two LeRobotDatasets written as episodes finish.

``<root>/frames``: every observation of an episode, in the recording layout (cameras,
state, torque, action, outcome flags), so ``lerobot-train --policy.type=vtlwm`` trains on
it and ``lerobot-imagine encode-latents`` turns it into per-frame latents.  Unlike a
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

Each finished episode is written to both and both datasets are finalized, so a killed run
loses at most the episode in progress; the next ``ReplayBuffer.open`` appends after it (and
drops an episode whose frames were written but whose transitions were not).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import torch
from lerobot.datasets import LeRobotDataset
from lerobot.datasets.dataset_tools import delete_episodes

from lerobot_imagine.envs.piper_env import JOINT_NAMES, TORQUE_NAMES
from lerobot_imagine.policies.imagine_rl.configuration_imagine_rl import next_observation_key

from .collect import CollectedEpisode

FPS = 30


def _identity(key: str) -> str:
    return key


def _observation_features(cameras: list[str], image_shape: tuple[int, int, int], key=_identity) -> dict:
    """o_t's columns, or o_{t+1}'s with ``key=next_observation_key``."""
    features = {key(f"observation.images.{c}"): {"dtype": "image", "shape": image_shape,
                                                  "names": ["height", "width", "channels"]} for c in cameras}
    features[key("observation.state")] = {"dtype": "float32", "shape": (14,),
                                          "names": [f"{j}.pos" for j in JOINT_NAMES]}
    features[key("observation.torque")] = {"dtype": "float32", "shape": (14,), "names": list(TORQUE_NAMES)}
    return features


def _flag(dtype: str = "bool") -> dict:
    return {"dtype": dtype, "shape": (1,), "names": None}


def frame_features(cameras: list[str], image_shape: tuple[int, int, int]) -> dict:
    return {
        **_observation_features(cameras, image_shape),
        "action": {"dtype": "float32", "shape": (14,), "names": [f"{j}.pos" for j in JOINT_NAMES]},
        "next.success": _flag(), "next.severe_failure": _flag(), "next.done": _flag(),
        "episode.success": _flag(), "episode.severe_failure": _flag(), "episode.seed": _flag("int64"),
    }


def transition_features(cameras: list[str], image_shape: tuple[int, int, int], latent_shape: tuple[int, ...],
                        chunk_shape: tuple[int, int]) -> dict:
    return {
        **_observation_features(cameras, image_shape),
        **_observation_features(cameras, image_shape, next_observation_key),
        "noise": {"dtype": "float32", "shape": tuple(latent_shape), "names": None},
        "action": {"dtype": "float32", "shape": tuple(chunk_shape), "names": None},
        "next.reward": _flag("float32"), "next.done": _flag(), "next.truncated": _flag(),
        "next.success": _flag(), "next.severe_failure": _flag(),
        "query.frame": _flag("int64"), "query.steps": _flag("int64"),
    }


def _observation_row(observation: dict, key=_identity) -> dict:
    row = {key(f"observation.images.{c}"): image for c, image in observation.get("pixels", {}).items()}
    row[key("observation.state")] = np.asarray(observation["agent_pos"], dtype=np.float32)
    row[key("observation.torque")] = np.asarray(observation["torque"], dtype=np.float32)
    return row


def transition_episodes(root: str | Path, repo_prefix: str = "local/buffer") -> tuple[LeRobotDataset, dict[int, dict]]:
    """The buffer's transitions, and per episode (in order): its transition ``rows``, its
    ``return`` (sum of query rewards) and whether it ``success``-ed."""
    transitions = LeRobotDataset(f"{repo_prefix}_transitions", root=Path(root) / "transitions")
    table = transitions.hf_dataset.select_columns(["episode_index", "next.reward", "next.success"])
    episodes: dict[int, dict] = {}
    for row, (index, reward, success) in enumerate(zip(table["episode_index"], table["next.reward"],
                                                       table["next.success"], strict=True)):
        episode = episodes.setdefault(int(index), {"rows": [], "return": 0.0, "success": False})
        episode["rows"].append(row)
        episode["return"] += float(torch.as_tensor(reward).reshape(-1)[0])
        episode["success"] |= bool(torch.as_tensor(success).reshape(-1)[0])
    return transitions, dict(sorted(episodes.items()))


def _save(dataset: LeRobotDataset) -> LeRobotDataset:
    """Save the episode in progress, finalize, and reopen for appending (in fresh files)."""
    dataset.save_episode()
    dataset.finalize()
    return LeRobotDataset.resume(dataset.repo_id, root=dataset.root)


def _total_episodes(dataset_root: Path) -> int:
    info = dataset_root / "meta" / "info.json"
    return json.loads(info.read_text())["total_episodes"] if info.is_file() else 0


def _drop_unpaired_episode(root: Path, repo_prefix: str) -> None:
    """A run killed between writing an episode's frames and its transitions leaves one
    episode of frames too many: remove it, so both streams hold the same episodes."""
    frames, transitions = _total_episodes(root / "frames"), _total_episodes(root / "transitions")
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


class ReplayBuffer:
    """``ReplayBuffer.open(root, ...)`` creates the two datasets or appends to them."""

    def __init__(self, root: Path, frames: LeRobotDataset, transitions: LeRobotDataset):
        self.root, self.frames, self.transitions = root, frames, transitions

    @classmethod
    def open(cls, root: str | Path, cameras: list[str], image_shape: tuple[int, int, int],
             latent_shape: tuple[int, ...], chunk_shape: tuple[int, int], repo_prefix: str = "local/buffer"):
        root = Path(root)
        _drop_unpaired_episode(root, repo_prefix)
        specs = {"frames": frame_features(cameras, image_shape),
                 "transitions": transition_features(cameras, image_shape, latent_shape, chunk_shape)}
        datasets = {}
        for name, features in specs.items():
            path = root / name
            if (path / "meta" / "info.json").is_file():
                dataset = LeRobotDataset.resume(f"{repo_prefix}_{name}", root=path)
                stored = {k: tuple(v["shape"]) for k, v in dataset.meta.features.items() if k in features}
                wanted = {k: tuple(v["shape"]) for k, v in features.items()}
                if stored != wanted:
                    raise ValueError(f"The buffer at {path} holds other features (cameras, image size, noise or "
                                     f"chunk shape differ); use another root.")
            else:
                dataset = LeRobotDataset.create(f"{repo_prefix}_{name}", FPS, root=path, robot_type="piper_sim",
                                                features=features, use_videos=False)
            datasets[name] = dataset
        return cls(root, datasets["frames"], datasets["transitions"])

    def add(self, episode: CollectedEpisode, seed: int, task: str) -> None:
        """Write one finished episode to both datasets and make them durable (frames first)."""
        if not episode.queries:
            raise ValueError("An episode with no query cannot be stored.")
        first_frame = self.frames.meta.total_frames
        self.frames = self._write_frames(episode, seed, task)
        self.transitions = self._write_transitions(episode, first_frame, task)

    def _write_frames(self, episode: CollectedEpisode, seed: int, task: str) -> LeRobotDataset:
        outcome = {"episode.success": np.array([episode.success]),
                   "episode.severe_failure": np.array([episode.severe_failure]),
                   "episode.seed": np.array([seed], dtype=np.int64)}
        final = {**episode.frames[-1], "observation": episode.final_observation}
        for frame in [*episode.frames, final]:
            self.frames.add_frame({
                **_observation_row(frame["observation"]), "action": np.asarray(frame["action"], dtype=np.float32),
                "next.success": np.array([frame["success"]]), "next.severe_failure": np.array([frame["severe_failure"]]),
                "next.done": np.array([frame["done"]]), **outcome, "task": task,
            })
        return _save(self.frames)

    def _write_transitions(self, episode: CollectedEpisode, first_frame: int, task: str) -> LeRobotDataset:
        for i, query in enumerate(episode.queries):
            following = episode.queries[i + 1]["frame_index"] if i + 1 < len(episode.queries) else None
            next_observation = (episode.frames[following]["observation"] if following is not None
                                else episode.final_observation)
            self.transitions.add_frame({
                **_observation_row(episode.frames[query["frame_index"]]["observation"]),
                **_observation_row(next_observation, next_observation_key),
                "noise": query["latent"].numpy().astype(np.float32), "action": query["chunk"].numpy().astype(np.float32),
                "next.reward": np.array([query["reward"]], dtype=np.float32),
                "next.done": np.array([query["terminal"]]), "next.truncated": np.array([query["truncated"]]),
                "next.success": np.array([query["success"]]), "next.severe_failure": np.array([query["severe_failure"]]),
                "query.frame": np.array([first_frame + query["frame_index"]], dtype=np.int64),
                "query.steps": np.array([query["steps"]], dtype=np.int64), "task": task,
            })
        return _save(self.transitions)

    def close(self) -> None:
        self.frames.finalize()
        self.transitions.finalize()
