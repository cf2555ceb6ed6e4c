"""Time per Imagine-RL gradient step (Algorithm 1: TD update of the 10-critic ensemble,
noise-critic distillation, actor and temperature) versus DSRL on the same batch and base.

    python benchmarks/bench_rl_step.py [--batch 64] [--steps 5] [--threads 2] \
        [--world_models configs/vtlwm/cpu.json configs/vtlwm/cpu_quick.json]

Base: ``flow_base`` at the CPU preset's size (random weights); world models: the sizes of
the given VTLWM presets (random weights), one Imagine-RL row each.  Each step decodes two batches of
noises through the frozen base (ā' for the target, ã for distillation); Imagine-RL also
imagines H_f = 10 steps with the frozen VTLWM for the two chunks it decodes (the executed
chunk's future is read from the buffer).
Target: Imagine-RL costs at most 1.3× DSRL.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.processor import make_default_pre_post_processors

from lerobot_imagine.base_policies import FlowBaseNoisePolicy
from lerobot_imagine.policies.flow_base import FlowBaseConfig, FlowBasePolicy
from lerobot_imagine.policies.imagine_rl import ImagineRLConfig, ImagineRLPolicy
from lerobot_imagine.policies.imagine_rl.configuration_imagine_rl import next_observation_key
from lerobot_imagine.policies.vtlwm import VTLWMConfig, VTLWMPolicy

CAMERAS = [f"observation.images.{c}" for c in ("left_wrist", "right_wrist", "top")]
SIZE = 64


def with_features(config, torque: bool = False):
    config.input_features = {c: PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE)) for c in CAMERAS}
    config.input_features["observation.state"] = PolicyFeature(FeatureType.STATE, (14,))
    if torque:
        config.input_features["observation.torque"] = PolicyFeature(FeatureType.STATE, (14,))
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (14,))}
    return config


def batch_of(size: int, world_model: VTLWMPolicy) -> dict:
    c = world_model.config
    dx, h, h_f = c.embed_dim + 14, c.history, 10
    batch = {}
    for key, prefix in ((lambda k: k, ""), (next_observation_key, "next.")):
        batch.update({key(cam): torch.rand(size, 3, SIZE, SIZE) for cam in CAMERAS})
        batch[key("observation.state")] = torch.randn(size, 14)
        batch[prefix + "wm.history"] = torch.randn(size, h, dx)
        batch[prefix + "wm.history_valid"] = torch.ones(size, h, dtype=torch.bool)
        batch[prefix + "wm.history_actions"] = torch.randn(size, h - 1, 14)
        batch[prefix + "wm.previous"] = torch.randn(size, h_f, dx)
        batch[prefix + "wm.previous_valid"] = torch.ones(size, h_f, dtype=torch.bool)
    batch["action"] = torch.randn(size, 30, 14)
    # The rollout under the executed chunk is stored once in the buffer (it learns nothing).
    batch["wm.executed_future"] = torch.randn(size, h_f, dx)
    batch["next.reward"] = -torch.ones(size)
    batch["next.done"] = torch.zeros(size)
    return batch


def seconds_per_step(policy: ImagineRLPolicy, batch: dict, steps: int) -> float:
    optimizer = torch.optim.Adam(policy.get_optim_params())
    times = []
    for _ in range(steps + 1):
        start = time.perf_counter()
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.update()
        times.append(time.perf_counter() - start)
    return sum(times[1:]) / steps  # the first step warms up


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--world_models", nargs="+", type=Path,
                        default=[Path("configs/vtlwm/cpu.json"), Path("configs/vtlwm/cpu_quick.json")])
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    base_config = with_features(FlowBaseConfig(device="cpu", push_to_hub=False))
    base = FlowBaseNoisePolicy(FlowBasePolicy(base_config), *make_default_pre_post_processors(base_config, None))
    sizes = ("image_size", "patch_size", "embed_dim", "encoder_depth", "encoder_heads", "predictor_dim",
             "predictor_depth", "predictor_heads", "action_embed_dim", "history")
    runs = [("DSRL", None)]
    for preset in args.world_models:
        fields = {k: v for k, v in json.loads(preset.read_text())["policy"].items() if k in sizes}
        wm_config = with_features(VTLWMConfig(device="cpu", push_to_hub=False, **fields), torque=True)
        runs.append((f"Imagine-RL, VTLWM {preset.name}", VTLWMPolicy(wm_config).eval()))

    rows = {}
    for name, world_model in runs:
        dims = {} if world_model is None else {"world_model_embed_dim": world_model.config.embed_dim}
        config = with_features(ImagineRLConfig(device="cpu", push_to_hub=False, image_size=SIZE,
                                               use_world_model=world_model is not None, **dims))
        policy = ImagineRLPolicy(config, base=base, world_model=world_model)
        batch = batch_of(args.batch, world_model or runs[1][1])
        rows[name] = (seconds_per_step(policy, batch, args.steps),
                      sum(p.numel() for n, p in policy.named_parameters() if not n.startswith("target_critic.")))
    print(f"\nbatch {args.batch}, 10 critics, {args.threads} CPU thread(s), mean of {args.steps} steps\n")
    print("| method | trainable params | s / gradient step | vs DSRL |")
    print("|---|---|---|---|")
    for name, (seconds, params) in rows.items():
        print(f"| {name} | {params / 1e6:.2f} M | {seconds:.3f} | {seconds / rows['DSRL'][0]:.2f}× |")


if __name__ == "__main__":
    main()
