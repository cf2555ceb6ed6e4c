"""Success and severe-failure rates of the scripted experts, per task, over many seeds.

    python benchmarks/bench_experts.py [--episodes 50] [--noise 0 1] [--csv out.csv]

Target: the clean expert (noise 0) succeeds on at least 90 % of 50 seeds per task; the
noisy expert must also fail, which is how failure demonstrations are made.
"""

from __future__ import annotations

import argparse
import csv
import time

from tqdm import tqdm

from lerobot_imagine.envs import TASKS, PiperEnv


def evaluate(task: str, noise: float, episodes: int) -> dict:
    env = PiperEnv(task, cameras=())
    success = severe = steps = 0
    start = time.perf_counter()
    for seed in tqdm(range(episodes), desc=f"{task} noise={noise:g}", leave=False):
        env.reset(seed=seed)
        expert = env.make_expert(expert_noise=noise, seed=seed)
        for _ in range(env.task.max_episode_steps):
            _, _, terminated, _, info = env.step(expert())
            steps += 1
            if terminated:
                break
        success += info["is_success"]
        severe += info["is_severe_failure"]
    return {
        "task": task,
        "noise": noise,
        "episodes": episodes,
        "success_rate": success / episodes,
        "severe_rate": severe / episodes,
        "steps_per_s": steps / (time.perf_counter() - start),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--noise", type=float, nargs="+", default=[0.0, 1.0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--csv", default=None, help="also write the table as CSV here")
    args = parser.parse_args()
    rows = [evaluate(task, noise, args.episodes) for task in args.tasks for noise in args.noise]
    print(f"\nScripted experts, seeds 0..{args.episodes - 1} (no cameras)\n")
    print("| task | noise | success | severe failure | expert steps/s |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['task']} | {r['noise']:g} | {r['success_rate']:.0%} | {r['severe_rate']:.0%} | {r['steps_per_s']:.0f} |")
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    ok = [r for r in rows if r["noise"] == 0 and r["success_rate"] >= 0.9]
    print(f"\n{len(ok)} of {sum(r['noise'] == 0 for r in rows)} tasks reach 90 % with the clean expert")


if __name__ == "__main__":
    main()
