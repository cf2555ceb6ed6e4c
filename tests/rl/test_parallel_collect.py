"""Collection from N sim workers at once (gymnasium's AsyncVectorEnv): the same episodes as
one at a time, in seed order, into a replay buffer that loads as LeRobotDatasets, and a
killed worker that loses only its episode in flight."""

import os
import signal

import pytest
import torch
from lerobot.datasets import LeRobotDataset
from support import tiny_parts

from lerobot_imagine.policies.imagine_rl import ImagineRLConfig, ImagineRLPolicy
from lerobot_imagine.recording import episode_outcomes
from lerobot_imagine.rl import collect_episode
from lerobot_imagine.rl.buffer import ReplayBuffer
from lerobot_imagine.rl.collect import base_latent, collect_in_parallel, fill_buffer_from, make_vector_sim
from lerobot_imagine.rl.online import OnlineTrainConfig
from lerobot_imagine.robots import PiperSimConfig

SEEDS = [3, 4, 5]


def assert_same_episodes(got, expected):
    assert len(got) == len(expected)
    for a, b in zip(got, expected, strict=True):
        assert len(a.frames) == len(b.frames) and len(a.queries) == len(b.queries)
        for fa, fb in zip(a.frames, b.frames, strict=True):
            torch.testing.assert_close(torch.as_tensor(fa["action"]), torch.as_tensor(fb["action"]), rtol=0, atol=1e-6)
            torch.testing.assert_close(torch.as_tensor(fa["observation"]["agent_pos"]),
                                       torch.as_tensor(fb["observation"]["agent_pos"]), rtol=0, atol=1e-6)
            assert (fa["success"], fa["severe_failure"], fa["done"]) == (fb["success"], fb["severe_failure"], fb["done"])
        for qa, qb in zip(a.queries, b.queries, strict=True):
            assert {k: qa[k] for k in ("frame_index", "steps", "reward", "terminal", "truncated")} == \
                   {k: qb[k] for k in ("frame_index", "steps", "reward", "terminal", "truncated")}
            torch.testing.assert_close(qa["chunk"], qb["chunk"], rtol=0, atol=1e-6)
            torch.testing.assert_close(qa["latent"], qb["latent"], rtol=0, atol=0)
        assert (a.success, a.severe_failure) == (b.success, b.severe_failure)


def test_two_workers_collect_the_episodes_of_one_at_a_time_into_one_buffer(tmp_path, holding_base):
    base, noise, env = holding_base
    # The base's noise is drawn per (episode seed, query): the same on one sim and on two workers.
    alone = [collect_episode(env, base, noise, base_latent(noise), seed) for seed in SEEDS]
    decoded = []

    def choose(batch, draws):
        decoded.append(len(batch["task"]))
        return base_latent(noise)(batch, draws)

    buffer = ReplayBuffer.open(tmp_path / "buffer", ["left_wrist", "right_wrist", "top"], (32, 32, 3),
                               noise.latent_shape, (30, 14))
    task = env.unwrapped.task_description
    episodes = fill_buffer_from(
        buffer, task, lambda seeds: collect_in_parallel(lambda: make_vector_sim("PressButton", 32, 2, 25), base, noise,
                                                        choose, seeds), target=len(SEEDS), seed=SEEDS[0])
    buffer.close()
    assert_same_episodes(episodes, alone)
    assert decoded[:3] == [2, 2, 2]  # both workers' observations decoded in one call per query

    frames = LeRobotDataset("local/buffer_frames", root=tmp_path / "buffer" / "frames")
    transitions = LeRobotDataset("local/buffer_transitions", root=tmp_path / "buffer" / "transitions")
    assert frames.num_episodes == transitions.num_episodes == len(SEEDS)
    assert [outcome["seed"] for outcome in episode_outcomes(frames)] == SEEDS
    batch = next(iter(torch.utils.data.DataLoader(transitions, batch_size=4, shuffle=True)))
    assert batch["action"].shape == (4, 30, 14) and batch["observation.next.state"].shape == (4, 14)
    # A DSRL step of Algorithm 1 reads the batch as lerobot-train hands it over.
    torch.manual_seed(0)
    config = tiny_parts.features(ImagineRLConfig(device="cpu", push_to_hub=False, use_world_model=False,
                                                 noise_parameterization="knots", noise_knots=4, image_size=32,
                                                 num_critics=2, feature_dim=32, head_hidden=32), 32)
    loss, logs = ImagineRLPolicy(config, base=base).forward(batch)
    assert torch.isfinite(loss) and logs["q_target_mean"] < 0  # -1 per query: every episode times out


def test_a_killed_worker_loses_only_its_episode_in_flight(holding_base):
    base, noise, env = holding_base
    alone = [collect_episode(env, base, noise, base_latent(noise), seed) for seed in SEEDS]
    started = []
    queries = []

    def make_envs():
        started.append(make_vector_sim("PressButton", 32, 2, 25))
        return started[-1]

    def choose(batch, draws):
        queries.append(len(batch["task"]))
        if len(queries) == 2:  # mid-episode of both workers: kill the second one's process
            os.kill(started[0].processes[1].pid, signal.SIGKILL)
        return base_latent(noise)(batch, draws)

    episodes = list(collect_in_parallel(make_envs, base, noise, choose, SEEDS))
    assert len(started) == 2  # the workers were started again once
    assert_same_episodes(episodes, alone)


def test_worker_counts_the_loop_refuses():
    with pytest.raises(ValueError, match="collect_workers must be at least 1, got 0"):
        OnlineTrainConfig(collect_workers=0)
    with pytest.raises(ValueError, match="one robot collects one episode at a time"):
        OnlineTrainConfig(collect_workers=2, robot=PiperSimConfig(), eval_episodes=0)
