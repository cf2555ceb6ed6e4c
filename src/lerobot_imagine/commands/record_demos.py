"""``lerobot-imagine record-demos``: expert demonstrations for several tasks, unattended.

One LeRobotDataset per task under ``--root`` (``<root>/<Task>``, repo id
``<repo_prefix>_<task>``), each recorded by :func:`lerobot_imagine.recording.record.record`
with the ``piper_expert`` teleoperator; ends with a Markdown table of what was kept.

    lerobot-imagine record-demos --episodes=100 --root=data/demos --keep=success --workers=4

``--workers=N`` runs N simulators at once, each on its own seed
(:mod:`lerobot_imagine.recording.expert_workers`); the finished episodes are written whole
and in seed order, so the dataset is the one a single simulator records for the same seeds.

``--operators`` records a mix of operator profiles (:mod:`lerobot_imagine.envs.operators`),
as many kept episodes of each as it says, one profile after the other into the same
dataset, the seeds going on from one to the next; each episode stores its operator:

    lerobot-imagine record-demos --episodes=100 --operators='{better: 40, okay: 30, worse: 30}' --keep=all
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from lerobot_imagine.config_parsing import parse_or_exit
from lerobot_imagine.envs import DEFAULT_OPERATOR, TASKS, check_operator, make_task
from lerobot_imagine.recording.expert_workers import expert_episodes_in_parallel
from lerobot_imagine.recording.features import episode_outcomes
from lerobot_imagine.recording.record import PiperDatasetConfig, PiperRecordConfig, Stopped, record
from lerobot_imagine.robots import PiperSimConfig
from lerobot_imagine.robots.config_piper_sim import check_image_size, check_seed
from lerobot_imagine.teleoperators import PiperExpertConfig


@dataclass
class RecordDemosConfig:
    #: Tasks to record (default: all four).
    tasks: list[str] = field(default_factory=lambda: list(TASKS))
    #: Episodes kept per task.
    episodes: int = 100
    root: Path = Path("data/demos")
    repo_prefix: str = "local/piper"
    #: Kept episodes per task of each operator profile, adding up to ``episodes``
    #: (e.g. ``{better: 40, okay: 30, worse: 30}``); default: every one by ``scripted``.
    operators: dict[str, int] | None = None
    #: The expert's noise knob.
    noise: float = 0.0
    #: PressButton only: each press's depth into its button drawn from [lo, hi] mm (default: the clean 10.5).
    press_depth_mm: list[float] | None = None
    #: ``success`` keeps successful episodes only; ``all`` keeps failures too.
    keep: str = "success"
    seed: int = 0
    image_height: int = 128
    image_width: int = 128
    #: Store the cameras as AV1 video (smaller on disk) or as images (faster to write and read).
    video: bool = True
    resume: bool = False
    push_to_hub: bool = False
    #: Simulators recording at once, each in its own process (1: one after another, in this process).
    workers: int = 1

    def __post_init__(self):
        if not self.noise >= 0:
            raise ValueError(f"--noise is the expert's noise scale and must be >= 0, got {self.noise}.")
        expert = PiperExpertConfig(noise=self.noise, press_depth_mm=self.press_depth_mm)
        for task in self.tasks:
            make_task(task).check_expert_options(expert.expert_options())
        if self.episodes < 1:
            raise ValueError(f"--episodes must be at least 1, got {self.episodes}.")
        for name, count in self.mix().items():
            check_operator(name, "operator in --operators")
            if not (isinstance(count, int) and count >= 1):
                raise ValueError(f"--operators gives {name!r} {count!r} episodes; each profile's count is a whole "
                                 f"number of at least 1.")
        if sum(self.mix().values()) != self.episodes:
            raise ValueError(f"--operators {self.operators} adds up to {sum(self.mix().values())} episodes, but "
                             f"--episodes is {self.episodes}; the counts must add up to it.")
        check_image_size(self.image_height, self.image_width, "--image_height and --image_width")
        check_seed(self.seed, "--seed")
        if self.workers < 1:
            raise ValueError(f"--workers is the number of simulators recording at once and must be at least 1, "
                             f"got {self.workers}.")

    def mix(self) -> dict[str, int]:
        """Kept episodes per task of each operator profile, in recording order."""
        return dict(self.operators) if self.operators is not None else {DEFAULT_OPERATOR: self.episodes}

    def record_configs(self) -> list[PiperRecordConfig]:
        """One recording per task and operator of the mix (task by task), every option
        checked before the first one starts; each operator after a task's first appends to
        its dataset."""
        last = list(self.mix())[-1]
        return [
            PiperRecordConfig(
                robot=PiperSimConfig(task=task.removesuffix("-v0"), seed=self.seed, image_height=self.image_height,
                                     image_width=self.image_width),
                teleop=PiperExpertConfig(operator=operator, noise=self.noise, press_depth_mm=self.press_depth_mm),
                dataset=PiperDatasetConfig(
                    repo_id=f"{self.repo_prefix}_{task.removesuffix('-v0').lower()}",
                    root=str(self.root / task.removesuffix("-v0")), num_episodes=count,
                    # A mix is pushed once, whole, after its last operator.
                    push_to_hub=self.push_to_hub and operator == last, video=self.video,
                ),
                keep=self.keep,
                resume=self.resume or i > 0,
            )
            for task in self.tasks
            for i, (operator, count) in enumerate(self.mix().items())
        ]


def main() -> None:
    logging.basicConfig(level=logging.WARNING)
    cfg = parse_or_exit(RecordDemosConfig)
    episodes = partial(expert_episodes_in_parallel, cfg.workers) if cfg.workers > 1 else None
    datasets, seconds = {}, {}
    for record_cfg in cfg.record_configs():
        name = record_cfg.robot.task
        start = time.perf_counter()
        try:
            datasets[name] = record(record_cfg, episodes=episodes)
        except Stopped as exc:
            print(f"Stopped by {exc} while recording {name}: every finished episode is saved; --resume=true "
                  f"appends more.")
            raise SystemExit(128 + exc.signum) from None
        seconds[name] = seconds.get(name, 0.0) + time.perf_counter() - start
    print("\n| task | episodes | successful | minutes | by operator (episodes / successful) |\n|---|---|---|---|---|")
    for name, dataset in datasets.items():
        outcomes = episode_outcomes(dataset)
        counts = {}
        for o in outcomes:
            n, ok = counts.get(o["operator"], (0, 0))
            counts[o["operator"]] = (n + 1, ok + o["success"])
        by_operator = ", ".join(f"{op} {n} / {ok}" for op, (n, ok) in counts.items())
        print(f"| {name} | {len(outcomes)} | {sum(o['success'] for o in outcomes)} | {seconds[name] / 60:.1f} | "
              f"{by_operator} |")


if __name__ == "__main__":
    main()
