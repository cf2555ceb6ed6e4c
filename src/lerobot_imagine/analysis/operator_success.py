"""How often each operator profile succeeds at a task, measured in the simulator.

Each episode runs the task's scripted expert as the operator (``envs.operators``) on its
own seed, without cameras, to the task's end or time-out, and is counted as a success, a
severe failure or a time-out; the episode's maximum of each of the task's progress numbers
(a button's travel, the insertion depth) says how far the failures got.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lerobot_imagine.confidence_intervals import wilson_interval
from lerobot_imagine.envs import PiperEnv, check_operator


@dataclass(frozen=True)
class OperatorSuccess:
    """One profile's episodes of one task."""

    task: str
    operator: str
    episodes: int
    successes: int
    severe_failures: int
    #: Mean over the episodes of each progress number's maximum in the episode.
    mean_progress: dict[str, float]

    @property
    def rate(self) -> float:
        return self.successes / self.episodes

    def markdown_row(self) -> str:
        lo, hi = wilson_interval(self.successes, self.episodes)
        progress = ", ".join(f"{name} {value:.1f}" for name, value in self.mean_progress.items())
        timed_out = self.episodes - self.successes - self.severe_failures
        return (f"| {self.task} | {self.operator} | {self.episodes} | {100 * self.rate:.0f} % "
                f"[{100 * lo:.0f}, {100 * hi:.0f}] | {self.severe_failures} | {timed_out} | {progress} |")


MARKDOWN_HEADER = ("| task | operator | episodes | success [95 % CI] | severe failures | timed out | "
                   "mean of each episode's maximum |\n|---|---|---|---|---|---|---|")


def operator_success(task: str, operator: str, episodes: int, first_seed: int = 0,
                     expert_noise: float = 0.0) -> OperatorSuccess:
    """Run ``episodes`` episodes of ``task`` (seeds ``first_seed`` on) as ``operator``.

    Args:
        task: a PIPER task name (``PressButton``, ...).
        operator: an operator profile's name (``envs.operators.OPERATORS``).
        episodes: how many episodes, at least 1.
        first_seed: the first episode's seed; the others follow it.
        expert_noise: the expert's noise knob, on top of the operator.
    """
    check_operator(operator)
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}.")
    env = PiperEnv(task, cameras=())
    successes = severe = 0
    peaks: list[dict[str, float]] = []
    try:
        for seed in range(first_seed, first_seed + episodes):
            _, info = env.reset(seed=seed)
            expert = env.make_expert(expert_noise=expert_noise, seed=seed, operator=operator)
            peak = dict(info["progress"])
            for _ in range(env.task.max_episode_steps):
                _, _, terminated, _, info = env.step(expert())
                peak = {name: max(peak[name], value) for name, value in info["progress"].items()}
                if terminated:
                    break
            successes += bool(info["is_success"])
            severe += bool(info["is_severe_failure"])
            peaks.append(peak)
    finally:
        env.close()
    mean = {name: float(np.mean([p[name] for p in peaks])) for name in peaks[0]}
    return OperatorSuccess(task, operator, episodes, successes, severe, mean)
