"""Training-step cost of the TA-VLA-style torque-aware ``flow_base`` against the plain one,
on a recorded dataset: data loading (LeRobot's dataset with the policy's delta frames,
one process) and the update (preprocessor, forward, backward, optimizer step), timed
separately and interleaved so that the two presets share the machine's load.

    python benchmarks/bench_torque_aware_step.py --dataset data/demos/PressButton [--steps 20] [--threads 1]

The torque-aware preset asks LeRobot for ``len(observation_delta_indices)`` frames of every
``observation.*`` key (images included), so its data loading grows with the number of
frames, while the model still encodes one frame's images.

Measured on 2 shared cores, 4 recorded PressButton episodes at 64² (images, not video),
batch 32, one thread, 20 steps: loading 0.69 s per batch for ``cpu`` (1 frame) against
1.53 s for ``cpu_torque_aware`` (5 frames: history -15, -10, -5, 0 and the target +10);
the update 0.104 s against 0.109 s.  Most of the loading cost is LeRobot querying every
observation key per frame, so 3 frames cost about as much as 5 (1.9× against 2.2×).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch
from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.policies.factory import make_policy, make_pre_post_processors

from lerobot_imagine.configs import PRESETS
from lerobot_imagine.policies.flow_base import FlowBaseConfig

PRESET_NAMES = ("cpu", "cpu_torque_aware")


def setup(preset: str, root: Path, repo_id: str):
    fields = json.loads((PRESETS / "flow_base" / f"{preset}.json").read_text())["policy"]
    config = FlowBaseConfig(**{k: v for k, v in fields.items() if k != "type"})
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    dataset = LeRobotDataset(repo_id, root=root, delta_timestamps=resolve_delta_timestamps(config, meta),
                             video_backend="pyav")
    policy = make_policy(config, ds_meta=meta)
    preprocessor, _ = make_pre_post_processors(config, dataset_stats=meta.stats)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    return config, policy.train(), preprocessor, optimizer, batches(dataset)


def batches(dataset):
    """Shuffled batches of 32, epoch after epoch, loaded in this process."""
    while True:
        yield from torch.utils.data.DataLoader(dataset, batch_size=32, shuffle=True, num_workers=0, drop_last=True)


def step(policy, preprocessor, optimizer, loader) -> tuple[float, float]:
    start = time.perf_counter()
    batch = next(loader)
    loaded = time.perf_counter()
    loss, _ = policy.forward(preprocessor(batch))
    loss.backward()
    optimizer.step()
    optimizer.zero_grad()
    return loaded - start, time.perf_counter() - loaded


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, required=True)
    parser.add_argument("--repo-id", default="local/piper_pressbutton")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    runs = {name: setup(name, args.dataset, args.repo_id) for name in PRESET_NAMES}
    times = {name: ([], []) for name in PRESET_NAMES}
    for _ in range(args.steps + 1):  # the first step of each is a warm-up
        for name, (_, *parts) in runs.items():
            data, update = step(*parts)
            times[name][0].append(data)
            times[name][1].append(update)
    print("| preset | observation frames | data (s / batch of 32) | update (s) | step (s) |\n|---|---|---|---|---|")
    for name, (data, update) in times.items():
        frames = len(runs[name][0].observation_delta_indices or [0])
        d, u = statistics.median(data[1:]), statistics.median(update[1:])
        print(f"| {name} | {frames} | {d:.3f} | {u:.3f} | {d + u:.3f} |")


if __name__ == "__main__":
    main()
