"""The online loop learns: on the synthetic steering problem, whose success depends only on
the noise (``support.synthetic``), the real loop (collection, the replay buffer
as LeRobotDatasets, the fast learner, checkpoints) lifts a 50 % base to at least 90 %.

A dead gradient, a sign error in a loss, an actor that ignores the observation or a buffer
whose rows are mixed up leaves it near 50 %, so this test can fail; the control at the end
shows that the same loop with the actor's updates cut off stays there."""

import json

import pytest
import torch
from support.synthetic import IMAGE, make_problem

from lerobot_imagine.confidence_intervals import wilson_interval
from lerobot_imagine.rl.collect import actor_latent, base_latent, collect_episode
from lerobot_imagine.rl.online import OnlineTrainConfig, OnlineTraining

EVAL_SEEDS = range(10_000, 10_100)  # disjoint from the loop's seeds 0 .. 47

SMALL_CRITIC = {"type": "imagine_rl", "feature_dim": 64, "head_hidden": 64, "num_critics": 4, "noise_bound": 1.5,
                "actor_lr": 3e-4, "critic_encoder_lr": 3e-4, "critic_lr": 1e-3}


def success_rate(env, base, noise, choose_latent) -> tuple[float, tuple[float, float]]:
    wins = sum(collect_episode(env, base, noise, choose_latent, seed, 10).success for seed in EVAL_SEEDS)
    return wins / len(EVAL_SEEDS), wilson_interval(wins, len(EVAL_SEEDS))


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Small networks step fastest on one thread, and do not slow down when other work
    shares the cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def run_loop(tmp_path, actor_lr: float, rounds: int = 2):
    preset = tmp_path / "preset.json"
    preset.write_text(json.dumps({"policy": {**SMALL_CRITIC, "actor_lr": actor_lr}}))
    cfg = OnlineTrainConfig(task="NoiseSign", base_policy_path="noise-mean-base", use_world_model=False,
                            output_dir=tmp_path / "run", warmup_episodes=16, warmup_steps=150, rounds=rounds,
                            episodes_per_round=16, steps_per_round=150, preset=preset,
                            noise_parameterization="steered_subspace", noise_modes=1, batch_size=64,
                            image_size=IMAGE, eval_episodes=0)
    cfg.learner.refresh_every = 50
    base, env = make_problem()
    torch.manual_seed(0)
    loop = OnlineTraining(cfg, base=base, env=env)
    return loop, loop.run()


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    return run_loop(tmp_path_factory.mktemp("learns"), actor_lr=3e-4)


def test_the_base_alone_succeeds_half_the_time():
    base, env = make_problem()
    from lerobot_imagine.frozen_bases import make_noise_parameterization

    noise = make_noise_parameterization("steered_subspace", 30, 14, modes=1)
    torch.manual_seed(0)
    rate, _ = success_rate(env, base, noise, base_latent(noise))
    assert 0.35 <= rate <= 0.65


def test_the_loop_lifts_the_base_to_at_least_90_percent(learned):
    loop, rows = learned
    assert rows[0]["episodes"] == 16 and 0.2 <= rows[0]["success_rate"] <= 0.8  # warm-up: the base alone
    assert rows[-1]["success_rate"] >= 0.8  # the actor's own (sampling) episodes in the last round
    rate, (low, _) = success_rate(loop.env, loop.base, loop.noise_param, actor_latent(loop.learner.policy))
    assert rate >= 0.9, f"the trained actor succeeds on {rate:.0%} of 100 held-out seeds"
    assert low > 0.8
    # The critic learned what the noise is worth: success (+5) above a time-out (−1 + γ V).
    assert rows[-1]["q_action_mean"] > 2.0


def test_the_checkpoint_acts_like_the_trained_actor(learned):
    loop, _ = learned
    from lerobot_imagine.lerobot_runs import checkpoint
    from lerobot_imagine.policies.imagine_rl import ImagineRLPolicy

    loaded = ImagineRLPolicy.from_pretrained(checkpoint(loop.train_dir), base=loop.base).eval()
    assert loaded.config.action_mode == "sample" and loaded.config.noise_parameterization == "steered_subspace"
    rate, _ = success_rate(loop.env, loop.base, loop.noise_param, actor_latent(loaded, deterministic=True))
    assert rate >= 0.9


def test_without_actor_updates_the_same_loop_stays_at_the_base(tmp_path):
    loop, rows = run_loop(tmp_path, actor_lr=0.0, rounds=1)
    rate, (_, high) = success_rate(loop.env, loop.base, loop.noise_param, actor_latent(loop.learner.policy))
    assert rate < 0.75 and high < 0.85
