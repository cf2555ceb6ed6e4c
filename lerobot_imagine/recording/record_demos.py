"""``lerobot-imagine record-demos``: expert demonstrations for several tasks, unattended.

One LeRobotDataset per task under ``--root`` (``<root>/<Task>``, repo id
``<repo_prefix>_<task>``), each recorded by :func:`lerobot_imagine.recording.record.record`
with the ``piper_expert`` teleoperator; ends with a Markdown table of what was kept.

    lerobot-imagine record-demos --episodes=100 --root=data/demos --keep=success
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import draccus

from lerobot_imagine.envs import TASKS
from lerobot_imagine.robots import PiperSimConfig
from lerobot_imagine.teleoperators import PiperExpertConfig

from .features import episode_outcomes
from .record import PiperDatasetConfig, PiperRecordConfig, record


@dataclass
class RecordDemosConfig:
    #: Tasks to record (default: all four).
    tasks: list[str] = field(default_factory=lambda: list(TASKS))
    #: Episodes kept per task.
    episodes: int = 100
    root: Path = Path("data/demos")
    repo_prefix: str = "local/piper"
    #: The expert's noise knob.
    noise: float = 0.0
    #: ``success`` keeps successful episodes only; ``all`` keeps failures too.
    keep: str = "success"
    seed: int = 0
    image_height: int = 128
    image_width: int = 128
    #: Store the cameras as AV1 video (smaller on disk) or as images (faster to write and read).
    video: bool = True
    resume: bool = False
    push_to_hub: bool = False


def main() -> None:
    logging.basicConfig(level=logging.WARNING)
    cfg = draccus.parse(config_class=RecordDemosConfig)
    rows = []
    for task in cfg.tasks:
        name = task.removesuffix("-v0")
        start = time.perf_counter()
        dataset = record(
            PiperRecordConfig(
                robot=PiperSimConfig(task=name, seed=cfg.seed, image_height=cfg.image_height,
                                     image_width=cfg.image_width),
                teleop=PiperExpertConfig(noise=cfg.noise),
                dataset=PiperDatasetConfig(
                    repo_id=f"{cfg.repo_prefix}_{name.lower()}", root=str(cfg.root / name),
                    num_episodes=cfg.episodes, push_to_hub=cfg.push_to_hub, video=cfg.video,
                ),
                keep=cfg.keep,
                resume=cfg.resume,
            )
        )
        outcomes = episode_outcomes(dataset)
        rows.append((name, len(outcomes), sum(o["success"] for o in outcomes), time.perf_counter() - start))
    print("\n| task | episodes | successful | minutes |\n|---|---|---|---|")
    for name, n, ok, seconds in rows:
        print(f"| {name} | {n} | {ok} | {seconds / 60:.1f} |")


if __name__ == "__main__":
    main()
