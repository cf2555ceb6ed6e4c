"""A LeRobotDataset on disk that grows by whole episodes, whatever stops the writer.

LeRobot writes an episode in place: the parquet file has no footer and ``meta/episodes``
no row until ``finalize()``, while ``meta/info.json`` already counts the episode, so a
kill in between (SIGKILL, a closed terminal, a container stop) or a full disk leaves a
dataset nothing can load.  :class:`EpisodeStore` lets LeRobot write each episode into a
staging copy of the dataset's metadata beside it and then moves the new files in:

1. ``.<name>.episode/writing``: ``meta/`` of the dataset (``info.json``, ``stats.json``,
   ``tasks.parquet`` copied; of the episodes' metadata a stand-in with the last episode
   only, removed once read), opened with ``LeRobotDataset.resume``; the episode is added,
   saved and finalized there, and every file is flushed to the disk (``fsync``).  A kill
   now loses only this episode.
2. ``writing`` is renamed ``written`` (atomic): the episode is complete.
3. Its files are moved into the dataset, each by an atomic rename, ``meta/info.json``
   last: until that rename the dataset reads as before (a reader sees at most an
   unreferenced file), after it the dataset has the new episode.

Opening a store finishes a ``written`` episode (step 3 again, idempotent) and deletes a
``writing`` one, so after any kill or power cut the dataset holds exactly the finished
episodes.  A lock (``flock``, released by the kernel when a process dies) keeps two
writers off one dataset.  Each episode gets its own data and video files (``resume``
starts new files), as the replay buffer's datasets do.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from lerobot.datasets import LeRobotDataset
from lerobot.datasets.compute_stats import get_feature_stats
from lerobot.datasets.utils import EPISODES_DIR

#: Metadata files LeRobot rewrites when an episode is saved: copied into the staging
#: folder (never hard-linked, or the rewrite would change the dataset's own file).
REWRITTEN_META = ("meta/info.json", "meta/stats.json", "meta/tasks.parquet")
REWRITTEN_META_NAMES = {Path(name).name for name in REWRITTEN_META}
INFO = "meta/info.json"


@contextmanager
def datasets_progress_bars_off():
    """Hugging Face ``datasets`` shows a "Map" bar for every episode LeRobot saves: off
    inside, as they were after.  (LeRobot's own ``SuppressProgressBars`` turns them on when
    it exits, so opening a dataset inside would undo this.)"""
    from datasets.utils import logging as datasets_logging

    were_off = datasets_logging.is_progress_bar_enabled() is False
    datasets_logging.disable_progress_bar()
    try:
        yield
    finally:
        if not were_off:
            datasets_logging.enable_progress_bar()


def per_column_stats_of_one_frame(episode_stats: dict, features: dict) -> dict:
    """LeRobot 0.6.1 gives a feature of shape (..., D) per frame (a transition's (H_a, A)
    chunk, its noise) per-column statistics (D,) over every row of an episode of two or
    more frames, but keeps the frame's own shape for an episode of one frame, whose
    statistics then cannot be aggregated with the dataset's.  For a one-frame episode the
    statistics are the frame's values, so the same per-column statistics over its rows are
    exactly computable from them; other features are returned as they are."""
    out = dict(episode_stats)
    for key, stats in episode_stats.items():
        feature = features.get(key, {})
        if feature.get("dtype") in ("image", "video", "string", "language") or len(feature.get("shape", ())) < 2:
            continue
        rows = np.asarray(stats["mean"]).reshape(-1, feature["shape"][-1])
        out[key] = {**get_feature_stats(rows, axis=0, keepdims=False), "count": np.asarray(stats["count"])}
    return out


def _one_frame_episodes_per_column(dataset: LeRobotDataset) -> None:
    """Make the staged dataset store a one-frame episode's statistics as every other
    episode's (:func:`per_column_stats_of_one_frame`)."""
    meta = dataset.meta
    save_episode = meta.save_episode

    def save(episode_index, episode_length, episode_tasks, episode_stats, episode_metadata):
        if episode_length == 1:
            episode_stats = per_column_stats_of_one_frame(episode_stats, meta.features)
        return save_episode(episode_index, episode_length, episode_tasks, episode_stats, episode_metadata)

    meta.save_episode = save


class DatasetLocked(RuntimeError):
    """Another process is writing to the dataset."""


def total_episodes(root: Path) -> int:
    info = Path(root) / INFO
    return json.loads(info.read_text())["total_episodes"] if info.is_file() else 0


def finished_episodes(root: str | Path) -> int:
    """Episodes of the dataset at ``root`` (0 when there is none) once what a killed writer
    left is repaired."""
    with EpisodeStore(root) as store:
        return store.total_episodes


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_tree(root: Path) -> None:
    for path in sorted(root.rglob("*"), reverse=True):
        _fsync(path)
    _fsync(root)


def _write_last_episode_stand_in(root: Path, staging: Path) -> Path | None:
    """Write, in the staging copy, what ``LeRobotDataset.resume`` needs of the episodes'
    metadata: the dataset's last episode, without its statistics (``stats/*``), under the
    name of the file that holds it.  Every writer of an episode reads only the last one
    (its chunk, file and frame indices, to write the next episode into new files), and
    LeRobot loads the episodes through ``datasets``, whose schema parsing costs about 2 s
    per file of this layout's many statistics columns (and grew with every episode when
    the staging copy linked every file).  The stand-in must go before publishing (it would
    replace the real file); returns its path."""
    files = sorted((root / EPISODES_DIR).glob("chunk-*/file-*.parquet"))
    if not files:
        return None
    table = pq.read_table(files[-1])
    last = table.select([c for c in table.column_names if not c.startswith("stats/")]).slice(table.num_rows - 1)
    stand_in = staging / files[-1].relative_to(root)
    stand_in.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(last, stand_in)
    return stand_in


def _publish_order(path: Path) -> tuple[int, str]:
    """Videos and data first, then the episode metadata, ``meta/info.json`` last."""
    name = path.as_posix()
    rank = 3 if name == INFO else 2 if name.startswith("meta/") else 1 if name.startswith("data/") else 0
    return rank, name


class EpisodeStore:
    """The dataset at ``root``, appended to one finished episode at a time.

    ``EpisodeStore(root)`` takes the dataset's lock and repairs what a killed writer left
    (see the module docstring); :meth:`append` adds an episode; :meth:`close` releases
    the lock.  Use it as a context manager.
    """

    def __init__(self, root: str | Path, repo_id: str = "local/dataset", recover: bool = True):
        self.root, self.repo_id = Path(root), repo_id
        self.work = self.root.parent / f".{self.root.name}.episode"
        self.work.mkdir(parents=True, exist_ok=True)
        self._lock = (self.work / "lock").open("w")
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock.close()
            raise DatasetLocked(
                f"Another process is writing to the dataset at {self.root} (it holds {self.work / 'lock'}); "
                f"wait for it to end or stop it first."
            ) from None
        if recover:  # False: the caller decides first whether a staged episode is published or dropped
            self.recover()

    @property
    def writing(self) -> Path:
        return self.work / "writing"

    @property
    def written(self) -> Path:
        return self.work / "written"

    @property
    def total_episodes(self) -> int:
        return total_episodes(self.root)

    def recover(self) -> None:
        """Finish publishing a complete episode, drop an incomplete one."""
        if self.written.is_dir():
            self._publish()
        shutil.rmtree(self.writing, ignore_errors=True)

    def append(self, frames: list[dict], fps: int, features: dict, robot_type: str, use_videos: bool,
               image_writer_threads: int = 0) -> None:
        """Write one finished episode (its frames as ``LeRobotDataset.add_frame`` takes
        them); ``fps``, ``features``, ``robot_type`` and ``use_videos`` are used when this
        is the dataset's first episode."""
        self.stage(frames, fps, features, robot_type, use_videos, image_writer_threads)
        self.publish()

    @property
    def staged(self) -> bool:
        """A complete episode waits in ``written`` to be published."""
        return self.written.is_dir()

    def stage(self, frames: list[dict], fps: int, features: dict, robot_type: str, use_videos: bool,
              image_writer_threads: int = 0) -> None:
        """Steps 1 and 2 of :meth:`append`: the episode is complete and fsynced in
        ``written``, the dataset unchanged until :meth:`publish` (or the next open)."""
        try:
            dataset = self._stage(fps, features, robot_type, use_videos, image_writer_threads)
            _one_frame_episodes_per_column(dataset)
            for frame in frames:
                dataset.add_frame(frame)
            with datasets_progress_bars_off():
                dataset.save_episode()
                dataset.finalize()
            _fsync_tree(self.writing)
        except BaseException:
            shutil.rmtree(self.writing, ignore_errors=True)
            raise
        self.writing.rename(self.written)
        _fsync(self.work)

    def publish(self) -> None:
        """Step 3: move the staged episode into the dataset, ``meta/info.json`` last."""
        self._publish()

    def discard(self) -> None:
        """Drop a staged episode instead of publishing it."""
        shutil.rmtree(self.written, ignore_errors=True)
        _fsync(self.work)

    def load(self, **kwargs) -> LeRobotDataset:
        return LeRobotDataset(self.repo_id, root=self.root, **kwargs)

    def close(self) -> None:
        """Release the lock; the staging folder goes once nothing is left in it."""
        if self._lock.closed:
            return
        shutil.rmtree(self.writing, ignore_errors=True)
        if not self.written.exists():
            shutil.rmtree(self.work, ignore_errors=True)
        self._lock.close()

    def __enter__(self) -> EpisodeStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _stage(self, fps, features, robot_type, use_videos, image_writer_threads) -> LeRobotDataset:
        shutil.rmtree(self.writing, ignore_errors=True)
        if not (self.root / INFO).is_file():
            return LeRobotDataset.create(self.repo_id, fps, root=self.writing, robot_type=robot_type,
                                         features=features, use_videos=use_videos,
                                         image_writer_threads=image_writer_threads)
        meta = self.root / "meta"
        shutil.copytree(meta, self.writing / "meta", copy_function=os.link,
                        ignore=lambda folder, names: {n for n in names if n in REWRITTEN_META_NAMES
                                                      or Path(folder, n) == self.root / EPISODES_DIR})
        for name in REWRITTEN_META:
            if (self.root / name).is_file():
                shutil.copy2(self.root / name, self.writing / name)
        stand_in = _write_last_episode_stand_in(self.root, self.writing)
        try:
            return LeRobotDataset.resume(self.repo_id, root=self.writing, image_writer_threads=image_writer_threads)
        finally:
            if stand_in is not None:
                stand_in.unlink()

    def _publish(self) -> None:
        files = sorted((p.relative_to(self.written) for p in self.written.rglob("*") if p.is_file()),
                       key=_publish_order)
        for name in files:
            source, target = self.written / name, self.root / name
            if target.exists() and os.path.samefile(source, target):
                continue  # an episode file of the dataset, hard-linked into the staging copy
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(source, target)
            _fsync(target.parent)
        shutil.rmtree(self.written)
        _fsync(self.work)
