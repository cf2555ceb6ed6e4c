"""Expert episodes recorded per minute with video encoding, where the time goes, and how
it scales with sim workers (``record-demos --workers=N``).

    python benchmarks/bench_record.py [--task PressButton] [--episodes 6] [--workers 1 2 4]

Runs the same seeds three ways and attributes the differences: the expert and physics
alone (no cameras), plus rendering the three 128×128 cameras, plus writing the
LeRobotDataset (frames, parquet, AV1 video encoding) through `lerobot-imagine record`.
Then records the same seeds again with each worker count of ``--workers`` (N = 1: one
simulator in this process; N > 1: N worker processes, their start-up included) and prints
episodes per minute against N = 1, with the machine's load from ``uptime`` before and after.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import tempfile
import time
from functools import partial
from pathlib import Path

from lerobot_imagine.envs import CAMERAS, PiperEnv
from lerobot_imagine.recording.expert_workers import expert_episodes_in_parallel
from lerobot_imagine.recording.record import PiperDatasetConfig, PiperRecordConfig, record
from lerobot_imagine.robots import PiperSimConfig


def run_episodes(task: str, episodes: int, cameras) -> tuple[float, int]:
    env = PiperEnv(task, cameras=cameras)
    steps = 0
    start = time.perf_counter()
    for seed in range(episodes):
        env.reset(seed=seed)
        expert = env.make_expert(seed=seed)
        for _ in range(env.task.max_episode_steps):
            _, _, terminated, _, _ = env.step(expert())
            steps += 1
            if terminated:
                break
    env.close()
    return time.perf_counter() - start, steps


def record_seconds(task: str, episodes: int, workers: int) -> float:
    """Wall seconds of recording ``episodes`` expert episodes with ``workers`` sim workers."""
    with tempfile.TemporaryDirectory() as tmp:
        cfg = PiperRecordConfig(
            robot=PiperSimConfig(task=task),
            dataset=PiperDatasetConfig(repo_id="local/bench", root=str(Path(tmp) / "ds"), num_episodes=episodes),
        )
        start = time.perf_counter()
        record(cfg, episodes=partial(expert_episodes_in_parallel, workers) if workers > 1 else None)
        return time.perf_counter() - start


def uptime() -> str:
    """The machine's load averages (1, 5, 15 min), as ``uptime`` prints them."""
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.split("load average:")[-1].strip()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="PressButton")
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    args = parser.parse_args()

    loads = [uptime()]
    sim_s, steps = run_episodes(args.task, args.episodes, cameras=())
    render_s, _ = run_episodes(args.task, args.episodes, cameras=CAMERAS)
    total_s = record_seconds(args.task, args.episodes, workers=1)
    per_workers = {n: total_s if n == 1 else record_seconds(args.task, args.episodes, n) for n in args.workers}
    loads.append(uptime())

    shares = {
        "expert + physics": sim_s,
        "rendering 3 cameras": render_s - sim_s,
        "dataset writing + video encoding": total_s - render_s,
    }
    print(f"\nRecording {args.episodes} expert episodes of {args.task} ({steps} frames, 3 cameras 128×128, AV1)\n")
    print(f"| episodes/min | frames/s | total s |\n|---|---|---|\n| {args.episodes / total_s * 60:.1f} | "
          f"{steps / total_s:.0f} | {total_s:.1f} |\n")
    print("| part | seconds | share |\n|---|---|---|")
    for part, seconds in shares.items():
        print(f"| {part} | {seconds:.1f} | {seconds / total_s:.0%} |")
    print(f"\nWith N sim workers ({os.cpu_count()} CPUs; load average {loads[0]} before, {loads[1]} after)\n")
    print("| sim workers | episodes/min | vs 1 | total s |\n|---|---|---|---|")
    for n, seconds in per_workers.items():
        print(f"| {n} | {args.episodes / seconds * 60:.1f} | {total_s / seconds:.2f}× | {seconds:.1f} |")


if __name__ == "__main__":
    main()
