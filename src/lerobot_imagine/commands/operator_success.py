"""``lerobot-imagine operator-success``: each operator profile's success rate, per task.

Runs every profile of ``--operators`` on ``--episodes`` seeds of every task of ``--tasks``
(the same seeds for each profile) in the simulator, without cameras, and prints one
Markdown table: success with its 95 % Wilson interval, severe failures, time-outs, and the
mean of each progress number's episode maximum (what is measured is documented in
:mod:`lerobot_imagine.analysis.operator_success`).

    lerobot-imagine operator-success --tasks=[PressButton] --episodes=50
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from lerobot_imagine.analysis.operator_success import MARKDOWN_HEADER, operator_success
from lerobot_imagine.config_parsing import parse_or_exit
from lerobot_imagine.envs import OPERATORS, TASKS, check_operator, make_task
from lerobot_imagine.robots.config_piper_sim import check_seed


@dataclass
class OperatorSuccessConfig:
    #: Tasks to measure (default: all four).
    tasks: list[str] = field(default_factory=lambda: list(TASKS))
    #: Operator profiles to measure (default: every one).
    operators: list[str] = field(default_factory=lambda: list(OPERATORS))
    #: Episodes per profile and task.
    episodes: int = 50
    #: The first episode's seed; the others follow it.
    seed: int = 0
    #: The expert's noise knob, on top of the operator.
    noise: float = 0.0

    def __post_init__(self):
        self.tasks = [make_task(task).name for task in self.tasks]
        for name in self.operators:
            check_operator(name, "operator in --operators")
        if self.episodes < 1:
            raise ValueError(f"--episodes must be at least 1, got {self.episodes}.")
        check_seed(self.seed, "--seed")
        if not self.noise >= 0:
            raise ValueError(f"--noise is the expert's noise scale and must be >= 0, got {self.noise}.")


def main() -> None:
    cfg = parse_or_exit(OperatorSuccessConfig)
    print(MARKDOWN_HEADER, flush=True)
    start = time.perf_counter()
    for task in cfg.tasks:
        for operator in cfg.operators:
            print(operator_success(task, operator, cfg.episodes, cfg.seed, cfg.noise).markdown_row(), flush=True)
    print(f"\n{len(cfg.tasks) * len(cfg.operators) * cfg.episodes} episodes in "
          f"{(time.perf_counter() - start) / 60:.1f} min.")


if __name__ == "__main__":
    main()
