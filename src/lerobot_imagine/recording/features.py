"""The dataset layout of a PIPER recording, in one place.

Per frame:

| key | shape | what |
|---|---|---|
| ``observation.images.<camera>`` | (H, W, 3) video | ``left_wrist``, ``right_wrist``, ``top`` |
| ``observation.state`` | (14,) | joint positions, names ``<joint>.pos`` |
| ``observation.torque`` | (14,) | actuator efforts, names ``<joint>.effort`` (N·m, N) |
| ``action`` | (14,) | joint targets, names ``<joint>.pos`` |
| ``next.success`` / ``next.severe_failure`` / ``next.done`` | (1,) bool | what this step led to |
| ``episode.success`` / ``episode.severe_failure`` | (1,) bool | how the whole episode ended |
| ``episode.seed`` | (1,) int64 | the simulator seed of the episode |
| ``episode.operator`` | (1,) int64 | the scripted expert's operator profile, by number (-1: none) |
| ``task`` | string | the task's instruction |

The episode-level columns are constant over an episode, so LeRobot's per-episode
statistics in ``meta/episodes`` carry them too (``stats/episode.success/max``), which is
how :func:`episode_outcomes` reads them without touching the frames.

LeRobot's own feature aggregation (used by ``lerobot-record``) folds every float of the
robot into ``observation.state``; :func:`piper_dataset_features` starts from exactly that
and moves the efforts into their own ``observation.torque`` column.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from lerobot.datasets import aggregate_pipeline_dataset_features, create_initial_features
from lerobot.processor import make_default_processors
from lerobot.utils.feature_utils import combine_feature_dicts

from lerobot_imagine.dataset_keys import (
    DONE,
    EPISODE_OPERATOR,
    EPISODE_SEED,
    EPISODE_SEVERE_FAILURE,
    EPISODE_SUCCESS,
    OBS_TORQUE,
    SEVERE_FAILURE,
    SUCCESS,
)
from lerobot_imagine.envs.operators import operator_name

EFFORT_SUFFIX = ".effort"

#: Episode-level outcome columns, by the name :func:`episode_outcomes` reports them under.
EPISODE_KEYS = {"success": EPISODE_SUCCESS, "severe_failure": EPISODE_SEVERE_FAILURE, "seed": EPISODE_SEED,
                "operator": EPISODE_OPERATOR}

OUTCOME_FEATURES = {
    SUCCESS: {"dtype": "bool", "shape": (1,), "names": None},
    SEVERE_FAILURE: {"dtype": "bool", "shape": (1,), "names": None},
    DONE: {"dtype": "bool", "shape": (1,), "names": None},
    EPISODE_SUCCESS: {"dtype": "bool", "shape": (1,), "names": None},
    EPISODE_SEVERE_FAILURE: {"dtype": "bool", "shape": (1,), "names": None},
    EPISODE_SEED: {"dtype": "int64", "shape": (1,), "names": None},
}
#: The column of the scripted expert's operator profile (:data:`EPISODE_OPERATOR`).
OPERATOR_FEATURE = {EPISODE_OPERATOR: {"dtype": "int64", "shape": (1,), "names": None}}


def piper_dataset_features(robot, use_videos: bool = True) -> dict[str, dict]:
    """LeRobot dataset features for a ``piper_sim`` robot, with torque in its own column."""
    teleop_action_processor, _, robot_observation_processor = make_default_processors()
    features = combine_feature_dicts(
        aggregate_pipeline_dataset_features(
            pipeline=teleop_action_processor,
            initial_features=create_initial_features(action=robot.action_features),
            use_videos=use_videos,
        ),
        aggregate_pipeline_dataset_features(
            pipeline=robot_observation_processor,
            initial_features=create_initial_features(observation=robot.observation_features),
            use_videos=use_videos,
        ),
    )
    features = with_torque_column(features)
    features.update(OUTCOME_FEATURES)
    features.update(OPERATOR_FEATURE)
    return features


def with_torque_column(features: dict[str, dict]) -> dict[str, dict]:
    """LeRobot's features of a robot (every float folded into ``observation.state``) with the
    ``<joint>.effort`` values moved into their own ``observation.torque`` column; features
    without efforts are returned as they are."""
    state = features["observation.state"]
    efforts = [n for n in state["names"] if n.endswith(EFFORT_SUFFIX)]
    if not efforts:
        return dict(features)
    positions = [n for n in state["names"] if not n.endswith(EFFORT_SUFFIX)]
    return {**features, "observation.state": {**state, "shape": (len(positions),), "names": positions},
            OBS_TORQUE: {"dtype": "float32", "shape": (len(efforts),), "names": efforts}}


def check_observation(observation: dict, features: dict[str, dict]) -> None:
    """Refuse an observation that would not make a valid frame, naming what is wrong.

    Checks that every camera image is present with the recorded shape, that the joint
    positions and efforts are all there (so the torque vector has the right length) and
    that no value is NaN or infinite.
    """
    for key, ft in features.items():
        if not key.startswith("observation."):
            continue
        if ft["dtype"] in ("video", "image"):
            camera = key.removeprefix("observation.images.")
            if camera not in observation:
                raise ValueError(f"Observation is missing camera {camera!r} (dataset feature {key}).")
            image = np.asarray(observation[camera])
            if image.shape != tuple(ft["shape"]):
                raise ValueError(f"Camera {camera!r} gave an image of shape {image.shape}, expected {tuple(ft['shape'])}.")
        else:
            missing = [name for name in ft["names"] if name not in observation]
            if missing:
                raise ValueError(
                    f"{key} needs {len(ft['names'])} values ({ft['names'][0]} ... {ft['names'][-1]}); "
                    f"the observation lacks {missing}."
                )
            values = np.array([observation[name] for name in ft["names"]], dtype=np.float64)
            if not np.all(np.isfinite(values)):
                bad = [name for name, v in zip(ft["names"], values, strict=True) if not np.isfinite(v)]
                raise ValueError(f"{key} has NaN or inf values for {bad}.")
    efforts = [k for k in observation if k.endswith(EFFORT_SUFFIX)]
    expected = features[OBS_TORQUE]["names"] if OBS_TORQUE in features else []
    if len(efforts) != len(expected):
        raise ValueError(f"Torque vector has {len(efforts)} efforts, expected {len(expected)} ({expected[:1]} ...).")


def episode_outcomes(dataset) -> list[dict]:
    """Per-episode ``{"episode_index", "success", "severe_failure", "seed", "operator", "length"}``,
    read from the episode metadata on disk (``meta/episodes/*/*.parquet``); ``operator`` is
    the scripted operator profile's name, None where no profile recorded the episode or the
    dataset was recorded before operators were (it has no ``episode.operator``)."""
    import pandas as pd
    import pyarrow.parquet as pq

    files = sorted((Path(dataset.root) / "meta" / "episodes").glob("*/*.parquet"))
    if not files:
        return []
    recorded = set(pq.read_schema(files[0]).names)
    keys = {name: key for name, key in EPISODE_KEYS.items() if f"stats/{key}/max" in recorded or name != "operator"}
    columns = ["episode_index", "length"] + [f"stats/{key}/max" for key in keys.values()]
    table = pd.concat([pd.read_parquet(f, columns=columns) for f in files]).sort_values("episode_index")
    return [
        {
            "episode_index": int(row["episode_index"]),
            "length": int(row["length"]),
            "operator": None,
            **{name: _scalar(row[f"stats/{key}/max"], name) for name, key in keys.items()},
        }
        for _, row in table.iterrows()
    ]


def _scalar(value, name: str):
    item = np.asarray(value).reshape(-1)[0]
    if name == "operator":
        return operator_name(int(item))
    return int(item) if name == "seed" else bool(item)
