"""Query-level rewards and episode collection in the real simulator with a frozen base."""

import pytest
import torch

import lerobot_imagine.envs  # noqa: F401  (registers piper/*)
from lerobot_imagine.rl import QueryRewards, collect_episode
from lerobot_imagine.rl.collect import base_latent


@pytest.mark.parametrize(
    ("success", "severe", "truncated", "expected"),
    [
        (False, False, False, (-1.0, False)),
        (True, False, False, (5.0, True)),
        (False, False, True, (-1.0, False)),
        (False, True, False, (-50.0, True)),
        (True, True, False, (-50.0, True)),  # damage on the last step outweighs success
    ],
)
def test_query_rewards(success, severe, truncated, expected):
    assert QueryRewards()(success, severe, truncated) == expected


def test_the_base_noise_of_an_episode_depends_on_its_seed_and_query_only(holding_base):
    """Warm-up noise is drawn per (episode seed, query): the same run after run, whatever
    the global RNG did in between, and different for another seed or query."""
    base, noise, env = holding_base
    torch.manual_seed(0)
    first = collect_episode(env, base, noise, base_latent(noise), seed=3)
    torch.manual_seed(1)
    again = collect_episode(env, base, noise, base_latent(noise), seed=3)
    other = collect_episode(env, base, noise, base_latent(noise), seed=4)
    latents = [torch.stack([q["latent"] for q in episode.queries]) for episode in (first, again, other)]
    assert latents[0].shape == (3, *noise.latent_shape)  # 25 steps: three queries
    torch.testing.assert_close(latents[0], latents[1], rtol=0, atol=0)
    assert not torch.allclose(latents[0], latents[2]) and not torch.allclose(latents[0][0], latents[0][1])
    assert abs(latents[0].std().item() - 1) < 0.2  # N(0, I)


def test_collect_episode_runs_queries_of_h_q_steps_until_the_time_out(holding_base):
    base, noise, env = holding_base
    latents = []

    def choose(batch, draws):
        assert draws == [(3, len(latents))]  # the episode's seed and the query's index
        assert batch["observation.images.top"].shape == (1, 3, 32, 32) and batch["task"][0]
        latents.append(torch.randn(1, *noise.latent_shape))
        return latents[-1]

    # Holding the home pose: neither success nor damage, so the time-out ends it after 25 steps.
    episode = collect_episode(env, base, noise, choose, seed=3)
    assert len(episode.frames) == 25
    assert [q["steps"] for q in episode.queries] == [10, 10, 5]
    assert [q["frame_index"] for q in episode.queries] == [0, 10, 20]
    assert [q["reward"] for q in episode.queries] == [-1.0, -1.0, -1.0]
    assert [q["truncated"] for q in episode.queries] == [False, False, True]
    assert not any(q["terminal"] for q in episode.queries)
    assert episode.episode_return == -3.0
    for query, latent in zip(episode.queries, latents, strict=True):
        assert torch.equal(query["latent"], latent[0]) and query["chunk"].shape == (30, 14)
    # The executed actions are the first H_q of each decoded chunk, as the simulator applied them.
    torch.testing.assert_close(torch.tensor(episode.frames[12]["action"]), episode.queries[1]["chunk"][2])
    assert episode.final_observation["pixels"]["top"].shape == (32, 32, 3)


def test_replay_buffer_writes_frames_and_transitions_that_reload(tmp_path, holding_base):
    from lerobot.datasets import LeRobotDataset

    from lerobot_imagine.rl.buffer import ReplayBuffer

    base, noise, env = holding_base
    open_buffer = lambda: ReplayBuffer.open(tmp_path / "buffer", ["left_wrist", "right_wrist", "top"],  # noqa: E731
                                            (32, 32, 3), noise.latent_shape, (30, 14))
    buffer = open_buffer()
    for seed in (0, 1):
        episode = collect_episode(env, base, noise, lambda b, draws: torch.randn(1, *noise.latent_shape), seed=seed)
        buffer.add(episode, seed, env.unwrapped.task_description)
    buffer.close()
    buffer = open_buffer()  # a later run appends
    episode = collect_episode(env, base, noise, lambda b, draws: torch.randn(1, *noise.latent_shape), seed=2)
    buffer.add(episode, 2, env.unwrapped.task_description)
    buffer.close()

    frames = LeRobotDataset("local/buffer_frames", root=tmp_path / "buffer" / "frames")
    transitions = LeRobotDataset("local/buffer_transitions", root=tmp_path / "buffer" / "transitions")
    assert frames.num_episodes == transitions.num_episodes == 3
    assert frames.num_frames == 3 * 26 and transitions.num_frames == 9  # 25 steps, 26 observations
    for i in range(transitions.num_frames):
        row = transitions[i]
        frame = frames[int(row["query.frame"])]
        torch.testing.assert_close(row["observation.state"], frame["observation.state"])
        torch.testing.assert_close(row["observation.images.top"], frame["observation.images.top"])
        assert row["action"].shape == (30, 14) and row["noise"].shape == noise.latent_shape
        torch.testing.assert_close(row["action"][0], frame["action"])  # the first executed action
        if i % 3 < 2:  # o_{t+1} is the next query's o_t within the episode
            torch.testing.assert_close(row["observation.next.state"], transitions[i + 1]["observation.state"])
        next_frame = frames[int(row["query.frame"]) + int(row["query.steps"])]
        torch.testing.assert_close(row["observation.next.state"], next_frame["observation.state"])
    rewards = [float(transitions[i]["next.reward"]) for i in range(3)]
    assert rewards == [-1.0, -1.0, -1.0]
    assert bool(transitions[2]["next.truncated"]) and not bool(transitions[2]["next.done"])


def test_reopening_drops_an_episode_whose_transitions_were_never_written(tmp_path, holding_base):
    from lerobot.datasets import LeRobotDataset

    from lerobot_imagine.rl.buffer import ReplayBuffer

    base, noise, env = holding_base
    open_buffer = lambda: ReplayBuffer.open(tmp_path / "buffer", ["left_wrist", "right_wrist", "top"],  # noqa: E731
                                            (32, 32, 3), noise.latent_shape, (30, 14))
    episodes = [collect_episode(env, base, noise, lambda b, draws: torch.randn(1, *noise.latent_shape), seed=s)
                for s in range(3)]
    buffer = open_buffer()
    for seed in (0, 1):
        buffer.add(episodes[seed], seed, env.unwrapped.task_description)
    # A buffer written before episodes were staged in both streams, killed between them:
    # episode 2's frames are published, its transitions not.
    rows = buffer._frame_rows(episodes[2], 2, env.unwrapped.task_description)
    buffer._stores["frames"].append(rows, 30, buffer.frames.features, "piper_sim", use_videos=False)
    buffer.close()
    buffer = open_buffer()
    assert buffer.frames.meta.total_episodes == buffer.transitions.meta.total_episodes == 2
    buffer.add(episodes[2], 2, env.unwrapped.task_description)
    buffer.close()
    frames = LeRobotDataset("local/buffer_frames", root=tmp_path / "buffer" / "frames")
    transitions = LeRobotDataset("local/buffer_transitions", root=tmp_path / "buffer" / "transitions")
    assert frames.num_frames == 3 * 26 and transitions.num_frames == 9
    seeds = frames.hf_dataset.select_columns(["episode.seed"])["episode.seed"]
    assert [int(torch.as_tensor(s).reshape(-1)[0]) for s in seeds[::26]] == [0, 1, 2]
    assert int(transitions[6]["query.frame"]) == 52  # episode 2's first frame, after the repair
    torch.testing.assert_close(transitions[6]["observation.state"], frames[52]["observation.state"])
