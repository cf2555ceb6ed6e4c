"""Env steps per second of the PIPER sim: with the three 128×128 cameras and with none,
for one env and for a 2-worker AsyncVectorEnv.

    python benchmarks/bench_sim.py [--steps 600] [--task PressButton]

Targets: >= 50 steps/s per core with three cameras, >= 400 steps/s without cameras.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import lerobot_imagine.envs  # noqa: F401  (registers piper/<Task>-v0)
from lerobot_imagine.envs import CAMERAS


def make(task: str, cameras: list[str]):
    return lambda: gym.make(f"piper/{task}-v0", cameras=cameras, max_episode_steps=10_000)


def steps_per_second(task: str, cameras: list[str], workers: int, steps: int) -> float:
    if workers == 1:
        env = make(task, cameras)()
    else:
        env = gym.vector.AsyncVectorEnv([make(task, cameras)] * workers, context="forkserver")
    obs, _ = env.reset(seed=0)
    hold = np.asarray(obs["agent_pos"], dtype=np.float32)
    rng = np.random.default_rng(0)
    for _ in range(5):  # warm up renderers and worker processes
        env.step(hold)
    start = time.perf_counter()
    for _ in range(steps // workers):
        env.step(hold + rng.normal(0, 0.02, hold.shape).astype(np.float32))
    elapsed = time.perf_counter() - start
    env.close()
    return (steps // workers) * workers / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--task", default="PressButton")
    args = parser.parse_args()
    rows = []
    for label, cameras in (("3 cameras 128×128", list(CAMERAS)), ("no cameras", [])):
        for workers in (1, 2):
            rate = steps_per_second(args.task, cameras, workers, args.steps)
            rows.append((label, workers, rate, rate / workers))
    print(f"\nPIPER sim, task {args.task}, {args.steps} steps per row\n")
    print("| observation | envs (processes) | steps/s | steps/s per env |")
    print("|---|---|---|---|")
    for label, workers, rate, per in rows:
        print(f"| {label} | {workers} | {rate:.0f} | {per:.0f} |")


if __name__ == "__main__":
    main()
