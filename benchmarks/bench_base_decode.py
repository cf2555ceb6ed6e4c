"""Decoding throughput of the frozen bases: K noises per observation in one batched call
(prefix computed once, shared by the K denoising passes) versus one batched call that
recomputes the prefix for every noise, and versus K separate calls.

    python benchmarks/bench_base_decode.py [--flow-base PATH] [--repeats 5] [--threads 2]

Rows: the shrunken π0 and π0.5 (LeRobot's classes at toy size, random weights) and the
CPU default ``flow_base`` (a trained checkpoint with ``--flow-base``, else random weights
of the same size).  Target: at least 3× the chunks per second at K = 8 from sharing the
prefix.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.processor import make_default_pre_post_processors

from lerobot_imagine.envs import CAMERAS
from lerobot_imagine.frozen_bases import FlowBaseNoisePolicy, Pi0NoisePolicy, Pi05NoisePolicy, load_frozen_base
from lerobot_imagine.policies.flow_base import FlowBaseConfig, FlowBasePolicy

# The toy-size VLAs are test support, not part of the package.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from support.tiny_vlas import shrunken_pi0  # noqa: E402


def random_flow_base() -> FlowBaseNoisePolicy:
    config = FlowBaseConfig(device="cpu", push_to_hub=False)
    config.input_features = {f"observation.images.{c}": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)) for c in CAMERAS}
    config.input_features["observation.state"] = PolicyFeature(FeatureType.STATE, (14,))
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (14,))}
    pre, post = make_default_pre_post_processors(config, None)
    return FlowBaseNoisePolicy(FlowBasePolicy(config), pre, post)


def observation(size: int) -> dict:
    obs = {f"observation.images.{c}": torch.rand(1, 3, size, size) for c in CAMERAS}
    obs["observation.state"] = torch.randn(1, 14)
    obs["task"] = ["press the button"]
    return obs


def chunks_per_second(base, obs, k: int, mode: str, repeats: int) -> float:
    """``shared``: one call, prefix once; ``recomputed``: one call on the observation
    repeated K times (batched, prefix K times); ``separate``: K calls."""
    noise = base.sample_noise(1, k)
    repeated = {key: value * k if key == "task" else value.expand(k, *value.shape[1:]) for key, value in obs.items()}
    decode = {
        "shared": lambda: base.decode(obs, noise),
        "recomputed": lambda: base.decode(repeated, noise[0]),
        "separate": lambda: [base.decode(obs, noise[:, i]) for i in range(k)],
    }[mode]
    decode()  # warm-up
    start = time.perf_counter()
    for _ in range(repeats):
        decode()
    return repeats * k / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flow-base", help="a trained flow_base checkpoint (default: random weights)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--k", type=int, nargs="+", default=[1, 8, 32])
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    bases = {}
    for variant, adapter in (("pi0", Pi0NoisePolicy), ("pi05", Pi05NoisePolicy)):
        policy, pre, post = shrunken_pi0(variant)
        bases[f"shrunken {variant}"] = (adapter(policy, pre, post), 32)
    flow = load_frozen_base(args.flow_base, device="cpu") if args.flow_base else random_flow_base()
    bases["flow_base" + ("" if args.flow_base else " (random weights)")] = (flow, flow.config.image_size)

    print(f"\n{args.threads} CPU thread(s), {args.repeats} repeats, chunk {flow.noise_shape}\n")
    print("| base | params | K | shared prefix, chunks/s | batched, prefix per noise | one call per noise "
          "| speed-up vs one call each | from sharing alone |")
    print("|---|---|---|---|---|---|---|---|")
    for name, (base, size) in bases.items():
        params = sum(p.numel() for p in base.policy.parameters())
        obs = observation(size)
        for k in args.k:
            shared, recomputed, separate = (chunks_per_second(base, obs, k, mode, args.repeats)
                                            for mode in ("shared", "recomputed", "separate"))
            print(f"| {name} | {params / 1e6:.2f} M | {k} | {shared:.1f} | {recomputed:.1f} | {separate:.1f} "
                  f"| {shared / separate:.2f}× | {shared / recomputed:.2f}× |")


if __name__ == "__main__":
    main()
