"""Episodes per minute collected from N piper sim workers at once (gymnasium's
AsyncVectorEnv, ``lerobot-imagine train --collect_workers=N``), with the frozen base
decoding the N observations of each query in one batched call, and the scaling expected on a
GPU box.

    python benchmarks/bench_parallel_collect.py [--workers 1 2 4] [--episodes 8] \\
        [--episode_length 150] [--image_size 64] [--base PATH] [--gpu_decode_ms 60]

Base: ``--base`` (a trained checkpoint), else ``flow_base`` at the CPU preset's size with
random weights holding the home pose (every episode then runs to the time-out, so all rows
collect the same number of steps).  N = 1 is :func:`collect_episode` in this process (the
loop's path without workers); N > 1 is :func:`collect_in_parallel`, its workers' start-up
reported apart.  Columns: episodes per minute once started, the batched decode's share of
the time, and ms per decode call.

The expected GPU table models a box with a core per worker and the base on a GPU: a query
costs one worker's simulation of H_q steps (measured here at N = 1) plus one decode call of
``--gpu_decode_ms`` (an assumption: a batched π0 decode is latency-bound, so N observations
cost about what one does), against one decode call per worker in turn.
"""

import argparse
import json
import os
import time

import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.processor import make_default_pre_post_processors

from lerobot_imagine.configs import find_preset
from lerobot_imagine.envs import CAMERAS
from lerobot_imagine.envs.piper_env import HOME_ARM, HOME_GRIPPER
from lerobot_imagine.frozen_bases import FlowBaseNoisePolicy, load_frozen_base, make_noise_parameterization
from lerobot_imagine.policies.flow_base import FlowBaseConfig, FlowBasePolicy
from lerobot_imagine.rl.collect import base_latent, collect_episode, collect_in_parallel, make_sim, make_vector_sim

TASK = "PressButton"


def holding_flow_base(image_size: int) -> FlowBaseNoisePolicy:
    torch.manual_seed(0)
    preset = json.loads(find_preset("configs/flow_base/cpu.json").read_text())["policy"]
    config = FlowBaseConfig(**{k: v for k, v in preset.items() if k in FlowBaseConfig.__dataclass_fields__})
    config.input_features = {f"observation.images.{c}": PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size))
                             for c in CAMERAS}
    config.input_features["observation.state"] = PolicyFeature(FeatureType.STATE, (14,))
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (14,))}
    home = torch.tensor([*HOME_ARM, HOME_GRIPPER] * 2)
    stats = {"action": {"mean": home, "std": torch.full((14,), 1e-3)},
             "observation.state": {"mean": home, "std": torch.ones(14)}}
    return FlowBaseNoisePolicy(FlowBasePolicy(config), *make_default_pre_post_processors(config, stats))


class DecodeClock:
    """Times every decode call of a base (wall seconds, calls)."""

    def __init__(self, base):
        self.seconds, self.calls, self._decode = 0.0, 0, base.decode
        base.decode = self

    def __call__(self, observation, noise):
        start = time.perf_counter()
        chunks = self._decode(observation, noise)
        self.seconds += time.perf_counter() - start
        self.calls += 1
        return chunks


def run(base, noise_param, workers: int, episodes: int, image_size: int, episode_length: int) -> dict:
    clock = DecodeClock(base)
    choose = base_latent(noise_param)
    startup = 0.0
    if workers == 1:
        env = make_sim(TASK, image_size, episode_length)
        start = time.perf_counter()
        collected = [collect_episode(env, base, noise_param, choose, seed, base.n_action_steps)
                     for seed in range(episodes)]
        env.close()
    else:
        def make_envs():
            nonlocal startup
            began = time.perf_counter()
            envs = make_vector_sim(TASK, image_size, workers, episode_length)
            envs.reset(seed=0)  # the workers have imported and built their sims
            startup = time.perf_counter() - began
            return envs

        start = time.perf_counter()
        collected = list(collect_in_parallel(make_envs, base, noise_param, choose, range(episodes),
                                             base.n_action_steps))
    seconds = time.perf_counter() - start - startup
    base.decode = clock._decode
    queries = sum(len(e.queries) for e in collected)
    return {"episodes_per_minute": 60 * episodes / seconds, "startup": startup, "decode_share": clock.seconds / seconds,
            "decode_ms": 1e3 * clock.seconds / clock.calls, "seconds": seconds, "queries": queries}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--episode_length", type=int, default=150)
    parser.add_argument("--image_size", type=int, default=64)
    parser.add_argument("--base", help="a trained base checkpoint (default: random weights holding the home pose)")
    parser.add_argument("--gpu_decode_ms", type=float, default=60.0, help="one batched decode call on the GPU box")
    args = parser.parse_args()
    torch.set_num_threads(1)

    base = load_frozen_base(args.base, device="cpu") if args.base else holding_flow_base(args.image_size)
    noise_param = make_noise_parameterization("full_chunk", base.chunk_size, base.action_dim)
    rows = {n: run(base, noise_param, n, args.episodes, args.image_size, args.episode_length) for n in args.workers}

    one = rows[min(rows)]
    print(f"\n{TASK}, {args.episodes} episodes of {args.episode_length} steps, three {args.image_size}² cameras, "
          f"{'random-weight CPU-preset flow_base' if not args.base else args.base} on CPU (1 torch thread), "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at the end\n")
    print("| sim workers | episodes / min | vs 1 | workers' start-up (s) | decode share | ms per decode call |")
    print("|---|---|---|---|---|---|")
    for n, row in rows.items():
        print(f"| {n} | {row['episodes_per_minute']:.1f} | {row['episodes_per_minute'] / one['episodes_per_minute']:.2f}× "
              f"| {row['startup']:.1f} | {100 * row['decode_share']:.0f} % | {row['decode_ms']:.1f} |")

    sim_s = (one["seconds"] * (1 - one["decode_share"])) / one["queries"]
    per_episode = one["queries"] / args.episodes
    decode_s = args.gpu_decode_ms / 1e3
    print(f"\nExpected on a GPU box with a core per worker: {sim_s * 1e3:.0f} ms of simulation per query per worker "
          f"(measured here, N = 1), {args.gpu_decode_ms:.0f} ms per decode call, {per_episode:.0f} queries per "
          f"episode\n")
    print("| sim workers | episodes / min, batched decode | one decode call per worker | speed-up from batching |")
    print("|---|---|---|---|")
    for n in sorted({1, 2, 4, 8, *args.workers}):
        batched = 60 * n / (per_episode * (sim_s + decode_s))
        serial = 60 * n / (per_episode * (sim_s + n * decode_s))
        print(f"| {n} | {batched:.1f} | {serial:.1f} | {batched / serial:.2f}× |")


if __name__ == "__main__":
    main()
