"""Time per Imagine-RL gradient step (Algorithm 1: TD update of the 10-critic ensemble,
noise-critic distillation, actor and temperature) versus DSRL on the same batch and base.

    python benchmarks/bench_rl_step.py [--batch 256] [--steps 20] [--threads 1] \
        [--preset configs/imagine_rl/cpu.json] \
        [--world_models configs/vtlwm/cpu.json configs/vtlwm/cpu_quick.json] [--decoding] [--quick]

Base: ``flow_base`` at the CPU preset's size (random weights); policy: the sizes of the
Imagine-RL preset (``--preset``) with the loop's noise (``steered_subspace``, 2 modes);
world models: the sizes of the given VTLWM presets (random weights), one Imagine-RL row each.

Rows "fast learner": the step ``lerobot-imagine train`` runs by default
(``lerobot_imagine.rl.learner``): the critics and the actor read the frozen base's
observation features, and the candidate chunks with their imagined futures come with the
batch, as do the confidence α, ρ and g^m of o's and o''s memories (stored per row), so the
step runs no frozen model.  Its cost of re-decoding ā' with the current actor
(and imagining its future) for a buffer of ``--rows`` rows every ``--refresh_every`` steps
is measured too and shown amortized per step.  With ``--decoding``, also the step that
decodes ā' and ã (and imagines their futures) at every step, over the paper's learned CNN
critic encoders (``lerobot-train`` with ``--decoding_preset``, ``configs/imagine_rl/paper.json``).
Targets: DSRL ≤ 25 ms per step at batch 256 with 10 critics; Imagine-RL ≤ 1.3× DSRL.
``--quick`` checks that the benchmark runs (batch 8, two steps, a buffer of 64 rows).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.processor import make_default_pre_post_processors
from lerobot.utils.constants import OBS_IMAGES, OBS_STATE

from lerobot_imagine.configs import find_preset
from lerobot_imagine.dataset_keys import (
    DONE,
    NEXT_OBSERVATION_PREFIX,
    NEXT_PREFIX,
    OBS_TORQUE,
    REWARD,
    WM_EXECUTED_FUTURE,
    WM_MEMORY,
    current_observation_key,
    next_observation_key,
)
from lerobot_imagine.envs import CAMERAS as SIM_CAMERAS
from lerobot_imagine.frozen_bases import FlowBaseNoisePolicy
from lerobot_imagine.policies.flow_base import FlowBaseConfig, FlowBasePolicy
from lerobot_imagine.policies.imagine_rl import ImagineRLConfig, ImagineRLPolicy
from lerobot_imagine.policies.imagine_rl.features import WorldModelHistory
from lerobot_imagine.policies.imagine_rl.modeling_imagine_rl import CANDIDATES
from lerobot_imagine.policies.imagine_rl.networks import BASE_FEATURES
from lerobot_imagine.policies.vtlwm import VTLWMConfig, VTLWMPolicy
from lerobot_imagine.rl.learner import make_optimizer

CAMERAS = [f"{OBS_IMAGES}.{c}" for c in SIM_CAMERAS]
SIZE = 64
#: The noise parameterization the online loop trains with (``lerobot-imagine train``).
LOOP_NOISE = {"noise_parameterization": "steered_subspace", "noise_modes": 2}


def with_features(config, torque: bool = False):
    config.input_features = {c: PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE)) for c in CAMERAS}
    config.input_features[OBS_STATE] = PolicyFeature(FeatureType.STATE, (14,))
    if torque:
        config.input_features[OBS_TORQUE] = PolicyFeature(FeatureType.STATE, (14,))
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (14,))}
    return config


def batch_of(size: int, world_model: VTLWMPolicy) -> dict:
    c = world_model.config
    dx, h, h_f = c.embed_dim + 14, c.history, c.horizon
    batch = {}
    for key, prefix in ((lambda k: k, ""), (next_observation_key, NEXT_PREFIX)):
        batch.update({key(cam): torch.rand(size, 3, SIZE, SIZE) for cam in CAMERAS})
        batch[key(OBS_STATE)] = torch.randn(size, 14)
        memory = (torch.randn(size, h, dx), torch.ones(size, h, dtype=torch.bool), torch.randn(size, h - 1, 14),
                  torch.randn(size, h_f, dx), torch.ones(size, h_f, dtype=torch.bool))
        batch.update({prefix + key: value for key, value in zip(WM_MEMORY, memory, strict=True)})
    batch["action"] = torch.randn(size, 30, 14)
    # The rollout under the executed chunk is stored once in the buffer (it learns nothing).
    batch[WM_EXECUTED_FUTURE] = torch.randn(size, h_f, dx)
    batch[REWARD] = -torch.ones(size)
    batch[DONE] = torch.zeros(size)
    return batch


def fast_batch_of(size: int, world_model: VTLWMPolicy, base: FlowBaseNoisePolicy, latent_shape) -> dict:
    """A batch as the fast learner's table gives it: φ(o), φ(o'), and the candidates."""
    batch = {k: v for k, v in batch_of(size, world_model).items() if "images" not in k and "state" not in k}
    dx, h_f = world_model.config.embed_dim + 14, 10
    batch[BASE_FEATURES] = torch.randn(size, base.feature_dim)
    batch[next_observation_key(BASE_FEATURES)] = torch.randn(size, base.feature_dim)
    batch[CANDIDATES + "fresh_noise"] = torch.randn(size, *latent_shape)
    for name in ("fresh", "next"):
        batch[CANDIDATES + f"{name}_chunks"] = torch.randn(size, 30, 14)
        batch[CANDIDATES + f"{name}_future"] = torch.randn(size, h_f, dx)
    return batch


def with_remembered(policy: ImagineRLPolicy, batch: dict) -> dict:
    """The batch with the confidence columns the fast learner's table stores per row."""
    if not policy.config.use_world_model:
        return batch
    for prefix in ("", NEXT_PREFIX):
        remembered = policy.features.remembered_columns(WorldModelHistory.from_batch(batch, prefix))
        batch = {**batch, **{prefix + k: v for k, v in remembered.items()}}
    return batch


def seconds_per_refreshed_row(policy: ImagineRLPolicy, batch: dict, repeats: int = 3) -> float:
    """Re-decoding ā' = π0(o', w') with the actor (and imagining X^fut) for one buffer row."""
    following = {current_observation_key(k): v for k, v in batch.items() if k.startswith(NEXT_OBSERVATION_PREFIX)}
    times = []
    with torch.no_grad():
        for _ in range(repeats + 1):
            start = time.perf_counter()
            latent, _ = policy.actor({BASE_FEATURES: policy.base.observation_features(following)})
            chunks = policy.decode(following, latent)
            if policy.config.use_world_model:
                policy.features.imagine(policy._memory(batch, NEXT_PREFIX), chunks)
            times.append(time.perf_counter() - start)
    return sum(times[1:]) / repeats / len(latent)

def seconds_per_step(policy: ImagineRLPolicy, batch: dict, steps: int) -> float:
    optimizer = make_optimizer(policy)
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
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--preset", type=Path, default=Path("configs/imagine_rl/cpu.json"),
                        help="the Imagine-RL preset whose policy sizes the fast learner's rows measure")
    parser.add_argument("--decoding_preset", type=Path, default=Path("configs/imagine_rl/paper.json"),
                        help="the Imagine-RL preset whose policy sizes the --decoding rows measure")
    parser.add_argument("--rows", type=int, default=4500, help="buffer rows whose ā' a refresh re-decodes")
    parser.add_argument("--refresh_every", type=int, default=500)
    parser.add_argument("--decoding", action="store_true", help="also the step that decodes at every step")
    parser.add_argument("--world_models", nargs="+", type=Path,
                        default=[Path("configs/vtlwm/cpu.json"), Path("configs/vtlwm/cpu_quick.json")])
    parser.add_argument("--quick", action="store_true", help="batch 8, two steps, 64 rows: check that it runs")
    args = parser.parse_args()
    if args.quick:
        args.batch, args.steps, args.rows = 8, 2, 64
    torch.set_num_threads(args.threads)

    base_config = with_features(FlowBaseConfig(device="cpu", push_to_hub=False))
    base = FlowBaseNoisePolicy(FlowBasePolicy(base_config), *make_default_pre_post_processors(base_config, None))
    sizes = ("image_size", "patch_size", "embed_dim", "encoder_depth", "encoder_heads", "predictor_dim",
             "predictor_depth", "predictor_heads", "action_embed_dim", "history")
    runs = [("DSRL", None)]
    for preset in args.world_models:
        fields = {k: v for k, v in json.loads(find_preset(preset).read_text())["policy"].items() if k in sizes}
        wm_config = with_features(VTLWMConfig(device="cpu", push_to_hub=False, **fields), torque=True)
        runs.append((f"Imagine-RL, VTLWM {preset.name}", VTLWMPolicy(wm_config).eval()))

    policy_sizes, paper_sizes = policy_fields(args.preset), policy_fields(args.decoding_preset)
    rows = {}
    for name, world_model in runs:
        dims = {} if world_model is None else {"world_model_embed_dim": world_model.config.embed_dim}
        reference = world_model or runs[1][1]
        fast = with_features(ImagineRLConfig(**policy_sizes, use_world_model=world_model is not None, **dims))
        policy = ImagineRLPolicy(fast, base=base, world_model=world_model)
        batch = with_remembered(policy, fast_batch_of(args.batch, reference, base, policy.noise_param.latent_shape))
        step = seconds_per_step(policy, batch, args.steps)
        refresh = seconds_per_refreshed_row(policy, batch_of(64, reference)) * args.rows / args.refresh_every
        rows[f"{name}, fast learner"] = (step, refresh, trainable(policy))
        if args.decoding:
            paper = with_features(ImagineRLConfig(**paper_sizes, use_world_model=world_model is not None, **dims))
            policy = ImagineRLPolicy(paper, base=base, world_model=world_model)
            rows[f"{name}, decoding every step, CNN encoders"] = (
                seconds_per_step(policy, with_remembered(policy, batch_of(args.batch, reference)),
                                 max(args.steps // 10, 2)), 0.0,
                trainable(policy))
    dsrl = rows["DSRL, fast learner"]
    print(f"\n{args.preset} sizes, {LOOP_NOISE['noise_parameterization']} noise with {LOOP_NOISE['noise_modes']} "
          f"modes, batch {args.batch}, {policy_sizes.get('num_critics', ImagineRLConfig.num_critics)} critics, "
          f"{args.threads} CPU thread(s), mean of {args.steps} steps; "
          f"ā' refresh: {args.rows} rows every {args.refresh_every} steps\n")
    print("| method | trainable params | ms / gradient step | + ā' refresh, ms / step | total vs DSRL |")
    print("|---|---|---|---|---|")
    for name, (seconds, refresh, params) in rows.items():
        print(f"| {name} | {params / 1e6:.2f} M | {1e3 * seconds:.1f} | {1e3 * refresh:.1f} | "
              f"{(seconds + refresh) / (dsrl[0] + dsrl[1]):.2f}× |")


def policy_fields(preset: Path) -> dict:
    """The ``policy`` fields of an Imagine-RL preset, on the CPU, for this benchmark's images
    and with the loop's noise parameterization."""
    fields = {k: v for k, v in json.loads(find_preset(preset).read_text())["policy"].items() if k != "type"}
    return {**fields, **LOOP_NOISE, "device": "cpu", "push_to_hub": False, "image_size": SIZE}


def trainable(policy: ImagineRLPolicy) -> int:
    return sum(p.numel() for n, p in policy.named_parameters() if not n.startswith("target_critic."))

if __name__ == "__main__":
    main()
