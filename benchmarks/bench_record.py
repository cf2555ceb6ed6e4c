"""Expert episodes recorded per minute with video encoding, and where the time goes.

    python benchmarks/bench_record.py [--task PressButton] [--episodes 6]

Runs the same seeds three ways and attributes the differences: the expert and physics
alone (no cameras), plus rendering the three 128×128 cameras, plus writing the
LeRobotDataset (frames, parquet, AV1 video encoding) through `lerobot-imagine record`.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from lerobot_imagine.envs import CAMERAS, PiperEnv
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="PressButton")
    parser.add_argument("--episodes", type=int, default=6)
    args = parser.parse_args()

    sim_s, steps = run_episodes(args.task, args.episodes, cameras=())
    render_s, _ = run_episodes(args.task, args.episodes, cameras=CAMERAS)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = PiperRecordConfig(
            robot=PiperSimConfig(task=args.task),
            dataset=PiperDatasetConfig(repo_id="local/bench", root=str(Path(tmp) / "ds"), num_episodes=args.episodes),
        )
        start = time.perf_counter()
        record(cfg)
        total_s = time.perf_counter() - start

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


if __name__ == "__main__":
    main()
