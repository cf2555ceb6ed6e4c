"""VTLWM training rate: the window pass against the sequence pass (``training_pass``), at the
sizes of a VTLWM preset, on synthetic frames of the preset's size (no video decoding: this
measures the update alone).

    python benchmarks/bench_vtlwm_step.py [--preset configs/vtlwm/cpu.json] [--steps 10] \
        [--segment_length 64] [--segments 4] [--threads 0] [--quick]

Window pass: a batch of the preset's ``batch_size`` windows of H + 1 frames.  Sequence pass:
a batch of ``--segments`` segments of ``--segment_length`` frames, each frame encoded once and
cut into its ``segment_length - H`` windows.  A step is the forward pass, the backward pass and
the AdamW step the preset trains with.  A predicted target is one (window, position) term of
the loss of Eq. 7 (H per window, the same in both passes); the rate is given per second of
wall-clock time and per CPU-second of this process (the acceptance measure: it does not depend
on how many threads or cores the step gets).  The passes alternate step by step so that they
share the machine's load; the first step of each warms up and is not counted.
``--quick`` checks that the benchmark runs (two steps of the smallest batches).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.utils.constants import OBS_IMAGES

from lerobot_imagine.configs import find_preset
from lerobot_imagine.dataset_keys import OBS_TORQUE
from lerobot_imagine.envs import CAMERAS as SIM_CAMERAS
from lerobot_imagine.policies.vtlwm import VTLWMConfig, VTLWMPolicy

CAMERAS = [f"{OBS_IMAGES}.{c}" for c in SIM_CAMERAS]
TORQUE_DIM = ACTION_DIM = 14


def make_policy(fields: dict, training_pass: str, segment_length: int) -> VTLWMPolicy:
    size = fields.get("image_size", VTLWMConfig.image_size)
    config = VTLWMConfig(**fields, training_pass=training_pass, segment_length=segment_length)
    config.input_features = {cam: PolicyFeature(FeatureType.VISUAL, (3, size, size)) for cam in CAMERAS}
    config.input_features[OBS_TORQUE] = PolicyFeature(FeatureType.STATE, (TORQUE_DIM,))
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}
    torch.manual_seed(0)
    return VTLWMPolicy(config).train()


def batch_of(policy: VTLWMPolicy, samples: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """``samples`` windows or segments (as the policy's pass reads them) of random frames."""
    c, frames = policy.config, policy.config.frames_per_sample
    batch = {cam: torch.rand(samples, frames, 3, c.image_size, c.image_size, generator=generator) for cam in CAMERAS}
    batch[OBS_TORQUE] = torch.randn(samples, frames, TORQUE_DIM, generator=generator)
    batch["action"] = torch.randn(samples, frames - 1, ACTION_DIM, generator=generator)
    return batch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", type=Path, default=Path("configs/vtlwm/cpu.json"))
    parser.add_argument("--steps", type=int, default=10, help="timed steps of each pass")
    parser.add_argument("--segment_length", type=int, default=64, help="frames per segment of the sequence pass")
    parser.add_argument("--segments", type=int, default=4, help="segments per batch of the sequence pass")
    parser.add_argument("--threads", type=int, default=0, help="torch's CPU threads (0 keeps torch's default)")
    parser.add_argument("--quick", action="store_true", help="two steps of the smallest batches: check that it runs")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    preset = json.loads(find_preset(args.preset).read_text())
    fields = {k: v for k, v in preset["policy"].items() if k in VTLWMConfig.__dataclass_fields__ and k != "type"}
    fields |= {"device": "cpu", "push_to_hub": False}
    windows_per_batch = preset.get("batch_size", 8)
    if args.quick:
        args.steps, windows_per_batch, args.segments = 1, 2, 1
        args.segment_length = fields.get("history", VTLWMConfig.history) + 3

    passes = {"window": (make_policy(fields, "window", args.segment_length), windows_per_batch),
              "sequence": (make_policy(fields, "sequence", args.segment_length), args.segments)}
    generator = torch.Generator().manual_seed(0)
    batches = {name: batch_of(policy, samples, generator) for name, (policy, samples) in passes.items()}
    optimizers = {name: policy.config.get_optimizer_preset().build(policy.parameters())
                  for name, (policy, _) in passes.items()}
    wall = {name: [] for name in passes}
    cpu = {name: [] for name in passes}
    for _ in range(args.steps + 1):
        for name, (policy, _) in passes.items():
            start_wall, start_cpu = time.perf_counter(), time.process_time()
            loss, _ = policy(batches[name])
            optimizers[name].zero_grad()
            loss.backward()
            optimizers[name].step()
            wall[name].append(time.perf_counter() - start_wall)
            cpu[name].append(time.process_time() - start_cpu)

    h = fields.get("history", VTLWMConfig.history)
    print(f"\n{args.preset}: history {h}, {len(CAMERAS)} cameras at {fields.get('image_size')}², "
          f"{torch.get_num_threads()} CPU thread(s), mean of {args.steps} step(s) after one warm-up\n")
    print("| pass | batch | frames encoded / step | predicted targets / step | s / step | CPU-s / step "
          "| targets / s | targets / CPU-s |")
    print("|---|---|---|---|---|---|---|---|")
    rates = {}
    for name, (policy, samples) in passes.items():
        frames = samples * policy.config.frames_per_sample
        targets = samples * (policy.config.frames_per_sample - h) * h
        seconds, cpu_seconds = (sum(times[1:]) / args.steps for times in (wall[name], cpu[name]))
        rates[name] = targets / cpu_seconds
        batch = (f"{samples} windows" if name == "window" else
                 f"{samples} segments of {policy.config.segment_length} frames")
        print(f"| {name} | {batch} | {frames} | {targets} | {seconds:.3f} | {cpu_seconds:.3f} | "
              f"{targets / seconds:.0f} | {targets / cpu_seconds:.0f} |")
    print(f"\nsequence pass / window pass, predicted targets per CPU-second: {rates['sequence'] / rates['window']:.1f}×")


if __name__ == "__main__":
    main()
