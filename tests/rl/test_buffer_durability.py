"""The replay buffer keeps exactly its finished episodes through a full disk (a failing
writer) and a power cut (the process ending between two renames of an episode's files):
after each, the buffer reopens with those episodes in both datasets and appends."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from lerobot.datasets import LeRobotDataset
from support.disk_faults import message_of_write_on_full_disk  # noqa: E402

from lerobot_imagine.recording.episode_store import EpisodeStore
from lerobot_imagine.rl.buffer import BufferWriteError, ReplayBuffer
from lerobot_imagine.rl.collect import CollectedEpisode

CAMERAS, IMAGE, LATENT, CHUNK = ["top"], (8, 8, 3), (2, 14), (6, 14)
QUERIES, STEPS = 3, 4


def synthetic_episode(seed: int, queries: int = QUERIES) -> CollectedEpisode:
    """An episode of ``queries`` queries of STEPS steps whose values encode the seed."""
    rng = np.random.default_rng(seed)

    def observation():
        return {"pixels": {c: rng.integers(0, 256, IMAGE, dtype=np.uint8) for c in CAMERAS},
                "agent_pos": rng.standard_normal(14).astype(np.float32),
                "torque": rng.standard_normal(14).astype(np.float32)}

    frames = [{"observation": observation(), "action": rng.standard_normal(14).astype(np.float32),
               "success": False, "severe_failure": False, "done": i == QUERIES * STEPS - 1}
              for i in range(queries * STEPS)]
    return CollectedEpisode(frames=frames, queries=[
        {"frame_index": q * STEPS, "latent": torch.full(LATENT, float(seed)),
         "chunk": torch.as_tensor(rng.standard_normal(CHUNK), dtype=torch.float32), "reward": -1.0, "terminal": False,
         "truncated": q == queries - 1, "success": False, "severe_failure": False, "steps": STEPS}
        for q in range(queries)], final_observation=observation())


def open_buffer(root) -> ReplayBuffer:
    return ReplayBuffer.open(root, CAMERAS, IMAGE, LATENT, CHUNK)


def add(buffer: ReplayBuffer, seed: int) -> None:
    buffer.add(synthetic_episode(seed), seed, "press the button")


def check_buffer(root: Path, seeds: list[int]) -> None:
    """Both datasets load with exactly these episodes, paired, and nothing is left staged."""
    frames = LeRobotDataset("local/buffer_frames", root=root / "frames")
    transitions = LeRobotDataset("local/buffer_transitions", root=root / "transitions")
    assert frames.num_episodes == transitions.num_episodes == len(seeds)
    assert frames.num_frames == len(seeds) * (QUERIES * STEPS + 1) and transitions.num_frames == len(seeds) * QUERIES
    stored = np.asarray(frames.hf_dataset.with_format("numpy")[:]["episode.seed"]).reshape(-1)
    assert stored[:: QUERIES * STEPS + 1].tolist() == seeds
    noise = np.asarray(transitions.hf_dataset.with_format("numpy")[:]["noise"])[:, 0, 0]
    assert noise.tolist() == [float(s) for s in seeds for _ in range(QUERIES)]
    for i in (0, transitions.num_frames - 1):  # o_t of a transition is its query.frame's observation
        row = transitions[i]
        torch.testing.assert_close(row["observation.state"], frames[int(row["query.frame"])]["observation.state"])
        torch.testing.assert_close(row["observation.images.top"],
                                   frames[int(row["query.frame"])]["observation.images.top"])
    assert sorted(p.name for p in root.iterdir()) == ["frames", "transitions"]  # no staging folder left


def reopen_and_append(root: Path, kept: list[int]) -> None:
    buffer = open_buffer(root)
    assert buffer.frames.meta.total_episodes == buffer.transitions.meta.total_episodes == len(kept)
    add(buffer, 7)
    buffer.close()
    check_buffer(root, [*kept, 7])


@pytest.mark.parametrize("stream", ["frames", "transitions"])
def test_full_disk_keeps_finished_episodes_and_says_what_failed(tmp_path, monkeypatch, stream):
    root = tmp_path / "buffer"
    buffer = open_buffer(root)
    add(buffer, 0)
    add(buffer, 1)
    message = message_of_write_on_full_disk(monkeypatch, f".{stream}.episode",  # the stream's staging folder
                                            lambda: add(buffer, 2), BufferWriteError)
    assert f"Writing episode 2 of the replay buffer to {root / stream} failed" in message
    assert "MiB free there" in message and "The 2 finished episode(s) before it are kept" in message
    buffer.close()
    reopen_and_append(root, [0, 1])



def exit_after_replace(folder: str, name: str) -> str:
    """The process ends once a file ``name`` under ``folder`` was renamed into the dataset."""
    return f"""
real_replace = os.replace
def replace(source, target):
    real_replace(source, target)
    if {folder!r} in str(target) and str(target).endswith({name!r}):
        os._exit(1)
store.os.replace = replace
"""


POWER_CUTS = {
    # The third episode is staged and fsynced for the frames, not yet for the transitions.
    "frames staged only": ("""
real_stage = store.EpisodeStore.stage
def stage(self, *args, **kwargs):
    real_stage(self, *args, **kwargs)
    if self.root.name == "frames" and self.total_episodes == 2:
        os._exit(1)
store.EpisodeStore.stage = stage
""", [0, 1]),
    # Both are staged; the frames' data file is in the dataset, its info.json not yet.
    "mid-publish of the frames": (exit_after_replace("frames/data/", "file-002.parquet"), [0, 1, 2]),
    # The frames are published; the transitions' episode metadata is in, its info.json not yet.
    "mid-publish of the transitions": (exit_after_replace("transitions/meta/episodes/", "file-002.parquet"),
                                       [0, 1, 2]),
}


@pytest.mark.parametrize("moment", list(POWER_CUTS))
def test_power_cut_between_renames_keeps_exactly_the_finished_episodes(tmp_path, moment):
    root = tmp_path / "buffer"
    fault, kept = POWER_CUTS[moment]
    script = (f"import os, sys\nsys.path[:0] = {[str(Path(__file__).parent), str(Path(__file__).parents[1])]!r}\n"
              "import lerobot_imagine.recording.episode_store as store\n" + fault +
              "from test_buffer_durability import add, open_buffer\n"
              f"buffer = open_buffer({str(root)!r})\n"
              "for seed in range(3):\n    add(buffer, seed)\n")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                            env=dict(os.environ, HF_HUB_OFFLINE="1"))
    assert result.returncode == 1, result.stderr[-3000:]
    reopen_and_append(root, kept)


def test_an_episode_that_ends_at_its_first_query_is_stored_beside_longer_ones(tmp_path):
    """One transition of (H_a, A) chunks: LeRobot alone would keep per-element statistics for
    it and then fail to aggregate them with the per-column ones of longer episodes."""
    root = tmp_path / "buffer"
    buffer = open_buffer(root)
    episodes = [synthetic_episode(1, queries=1), synthetic_episode(2), synthetic_episode(3, queries=1)]
    for seed, episode in enumerate(episodes, start=1):
        buffer.add(episode, seed, "press the button")
    buffer.close()
    transitions = LeRobotDataset("local/buffer_transitions", root=root / "transitions")
    assert transitions.num_episodes == 3 and transitions.num_frames == 1 + QUERIES + 1
    chunks = np.concatenate([q["chunk"].numpy() for e in episodes for q in e.queries])  # every row of every chunk
    stats = transitions.meta.stats["action"]
    assert stats["mean"].shape == stats["std"].shape == (CHUNK[1],)
    np.testing.assert_allclose(stats["mean"], chunks.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats["std"], chunks.std(0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(stats["min"], chunks.min(0))
    np.testing.assert_allclose(stats["max"], chunks.max(0))


def test_an_appended_episode_stages_only_its_own_files_and_leaves_the_earlier_ones_as_they_were(tmp_path, monkeypatch):
    """Writing episode N reads nothing of episodes 0..N-2 (its cost does not grow with the
    buffer) and changes no file of theirs; its metadata row carries its statistics."""
    root = tmp_path / "buffer"
    buffer = open_buffer(root)
    for seed in (1, 2, 3):
        add(buffer, seed)
    before = {path: path.read_bytes() for stream in ("frames", "transitions")
              for path in [*(root / stream / "data").rglob("*.parquet"), *(root / stream / "meta/episodes").rglob("*.parquet")]}
    staged = {}
    real_stage = EpisodeStore.stage

    def stage(self, *args, **kwargs):
        real_stage(self, *args, **kwargs)
        staged[self.root.name] = sorted(p.relative_to(self.written).as_posix()
                                        for p in self.written.rglob("*") if p.is_file())

    monkeypatch.setattr(EpisodeStore, "stage", stage)
    add(buffer, 4)
    buffer.close()
    new = ["data/chunk-000/file-003.parquet", "meta/episodes/chunk-000/file-003.parquet",
           "meta/info.json", "meta/stats.json", "meta/tasks.parquet"]
    assert staged == {"frames": new, "transitions": new}
    assert all(path.read_bytes() == content for path, content in before.items()) and len(before) == 2 * 2 * 3
    for stream in ("frames", "transitions"):
        row = pq.read_table(root / stream / new[1]).to_pylist()
        assert len(row) == 1 and row[0]["episode_index"] == 3 and row[0]["stats/observation.state/count"] == [
            QUERIES * STEPS + 1 if stream == "frames" else QUERIES]
    check_buffer(root, [1, 2, 3, 4])
