"""Run one episode of the simulator in VLA queries: at every query a noise source picks
the latent w, the frozen base decodes a chunk ā = π0(o, ε(w)) and its first H_q actions
are executed.  Both streams come back: every control step (for the world model and its
per-frame latents) and every query (the RL transitions).

:func:`collect_episode` runs one episode in one environment; :func:`collect_in_parallel`
runs the episodes of many seeds on N sim workers at once (gymnasium's ``AsyncVectorEnv``),
the N observations of each query decoded in one batched call, and :func:`fill_buffer` /
:func:`fill_buffer_from` write either's episodes into the replay buffer in seed order."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from functools import partial

import gymnasium as gym
import numpy as np
import torch
from lerobot.utils.constants import OBS_IMAGES, OBS_STATE
from tqdm import tqdm

from lerobot_imagine.dataset_keys import OBS_TORQUE
from lerobot_imagine.envs.sim_workers import WorkerSlot, episodes_in_seed_order, make_worker_envs, worker_observation
from lerobot_imagine.frozen_bases import FrozenNoiseSteerablePolicy, NoiseParameterization

from .rewards import QueryRewards

#: Queries an episode may have with noise of their own (:func:`query_noise_generator`).
QUERIES_PER_SEED = 1 << 20


def env_observation_to_batch(observation: dict, task: str, device: torch.device | str = "cpu") -> dict:
    """A PiperEnv observation as a LeRobot batch of one: images (1, 3, H, W) in [0, 1],
    state and torque (1, 14), and the task string."""
    batch = {
        f"{OBS_IMAGES}.{camera}": torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float() / 255
        for camera, image in observation.get("pixels", {}).items()
    }
    batch[OBS_STATE] = torch.from_numpy(observation["agent_pos"])[None].float()
    batch[OBS_TORQUE] = torch.from_numpy(observation["torque"])[None].float()
    return {**{k: v.to(device) for k, v in batch.items()}, "task": [task]}


@dataclass
class CollectedEpisode:
    #: One dict per control step: the observation before the action, the action, and the
    #: step's outcome flags.
    frames: list[dict] = field(default_factory=list)
    #: One dict per query: the frame index where it started, w, ā, reward, terminal, ...
    queries: list[dict] = field(default_factory=list)
    success: bool = False
    severe_failure: bool = False
    #: The observation after the last step (o_{T}), for the last transition's o'.
    final_observation: dict | None = None
    #: The task's progress numbers (``info["progress"]``), each at its maximum over the episode.
    progress: dict[str, float] = field(default_factory=dict)

    def record_progress(self, progress: dict) -> None:
        """Keep each progress number at its maximum so far (keys starting with ``_`` are a
        vector env's masks)."""
        for key, value in progress.items():
            if not key.startswith("_"):
                self.progress[key] = max(self.progress.get(key, float("-inf")), float(value))

    @property
    def episode_return(self) -> float:
        return float(sum(q["reward"] for q in self.queries))


#: ``choose_latent(batch, draws) -> w``: the latents (N, *latent_shape) for a batch of N
#: observations; ``draws`` names each one's (episode seed, query index in its episode), so
#: that seeded noise (:func:`base_latent`) is the same whichever worker runs the episode.
ChooseLatent = Callable[[dict, list[tuple[int, int]]], torch.Tensor]


@torch.no_grad()
def collect_episode(env, base: FrozenNoiseSteerablePolicy, noise_param: NoiseParameterization,
                    choose_latent: ChooseLatent, seed: int, n_action_steps: int = 10,
                    rewards: QueryRewards = QueryRewards()) -> CollectedEpisode:
    """``choose_latent`` gives w of shape (1, *noise_param.latent_shape) at each query:
    :func:`base_latent` for the base alone (w ~ N(0, I)), :func:`actor_latent` for the RL rounds."""
    observation, _ = env.reset(seed=seed)
    task = env.unwrapped.task_description
    episode = CollectedEpisode()
    done = False
    while not done:
        batch = env_observation_to_batch(observation, task, base.device)
        latent = choose_latent(batch, [(seed, len(episode.queries))])
        chunk = base.decode(batch, noise_param.to_chunk(latent.to(base.device)))[0].cpu()
        start = len(episode.frames)
        success = severe = truncated = False
        for action in chunk[:n_action_steps].numpy():
            next_observation, _, terminated, truncated, info = env.step(action)
            episode.frames.append({"observation": observation, "action": action, "success": info["is_success"],
                                   "severe_failure": info["is_severe_failure"], "done": terminated or truncated})
            episode.record_progress(info.get("progress", {}))
            observation = next_observation
            success, severe = info["is_success"], info["is_severe_failure"]
            if terminated or truncated:
                break
        done = end_query(episode, start, latent[0].cpu(), chunk, success, severe, truncated, rewards)
    episode.final_observation = observation
    return episode


def end_query(episode: CollectedEpisode, start: int, latent: torch.Tensor, chunk: torch.Tensor, success: bool,
              severe: bool, truncated: bool, rewards: QueryRewards) -> bool:
    """Record the query that started at frame ``start`` and ran ``chunk`` from ``latent``;
    true when it ended the episode (its outcome is then the episode's)."""
    reward, terminal = rewards(success, severe, truncated and not (success or severe))
    episode.queries.append({"frame_index": start, "steps": len(episode.frames) - start, "latent": latent,
                            "chunk": chunk, "reward": reward, "terminal": terminal,
                            "truncated": truncated and not terminal, "success": success, "severe_failure": severe})
    episode.success, episode.severe_failure = success, severe
    return terminal or truncated


def collect_expert_episode(env, seed: int, expert_noise: float = 0.0, n_action_steps: int = 10, chunk_size: int = 30,
                           rewards: QueryRewards = QueryRewards()) -> CollectedEpisode:
    """One episode of the task's scripted expert (``expert_noise`` > 0 makes it fail often), stored
    like a steered one: queries of ``n_action_steps`` control steps whose chunk ā is the next
    ``chunk_size`` actions the expert took (the last one repeated past the end) and whose
    latent is zero.  Held-out trajectories of both outcomes for the critic analysis."""
    observation, _ = env.reset(seed=seed)
    expert = env.unwrapped.make_expert(expert_noise=expert_noise, seed=seed)
    episode, done, truncated = CollectedEpisode(), False, False
    while not done:
        action = expert()
        following, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        episode.frames.append({"observation": observation, "action": action, "success": info["is_success"],
                               "severe_failure": info["is_severe_failure"], "done": done})
        observation = following
    actions = torch.as_tensor(np.array([frame["action"] for frame in episode.frames]), dtype=torch.float32)
    padded = torch.cat([actions, actions[-1:].expand(chunk_size, -1)])
    for start in range(0, len(episode.frames), n_action_steps):
        end = min(start + n_action_steps, len(episode.frames))
        last, ended = episode.frames[end - 1], end == len(episode.frames)
        timed_out = ended and truncated and not (last["success"] or last["severe_failure"])
        reward, terminal = rewards(last["success"], last["severe_failure"], timed_out)
        episode.queries.append({"frame_index": start, "steps": end - start,
                                "latent": torch.zeros(chunk_size, actions.shape[1]),
                                "chunk": padded[start:start + chunk_size], "reward": reward, "terminal": terminal,
                                "truncated": timed_out, "success": last["success"],
                                "severe_failure": last["severe_failure"]})
    episode.success, episode.severe_failure = last["success"], last["severe_failure"]
    episode.final_observation = observation
    return episode


@torch.no_grad()
def collect_in_parallel(make_envs: Callable[[], gym.vector.VectorEnv], base: FrozenNoiseSteerablePolicy,
                        noise_param: NoiseParameterization, choose_latent: ChooseLatent,
                        seeds: Iterable[int],
                        n_action_steps: int = 10, rewards: QueryRewards = QueryRewards(),
                        ) -> Iterator[CollectedEpisode]:
    """The episodes of ``seeds``, in that order, from the N sim workers of ``make_envs()``
    (an ``AsyncVectorEnv`` with autoreset disabled, :func:`make_vector_sim`), driven by
    :func:`lerobot_imagine.envs.sim_workers.episodes_in_seed_order`: each worker runs one seed's
    episode at a time, exactly as :func:`collect_episode` would; at every query the base
    decodes the chunks of all the workers in one batched call (``choose_latent`` gets the N
    observations with their episodes' seeds and query indices, and returns N latents).

    A worker that dies loses only its episode in flight: its seed is run again from its
    start, and the others re-execute the chunks they had recorded (the simulator is
    deterministic) and go on."""
    task = None

    def advance(envs, slots: list[WorkerSlot]) -> list[int]:
        nonlocal task
        task = task or envs.get_attr("task_description")[0]
        live = [i for i, slot in enumerate(slots) if slot.seed is not None]
        queries = _choose_chunks(slots, live, base, noise_param, choose_latent, task)
        return _run_chunks(envs, slots, queries, n_action_steps, rewards)

    def carry_over(slot: WorkerSlot) -> WorkerSlot:
        return WorkerSlot(seed=slot.seed, episode=CollectedEpisode(),
                          replay=[(q["latent"], q["chunk"]) for q in slot.episode.queries])

    for _, episode in episodes_in_seed_order(make_envs, seeds, CollectedEpisode, advance, carry_over):
        yield episode


def _choose_chunks(workers: list[WorkerSlot], live: list[int], base, noise_param, choose_latent, task: str) -> dict:
    """Worker index -> (latent, chunk) of this query: re-executed from the worker's replay,
    else decoded for all such workers in one batched call."""
    queries = {i: workers[i].replay.pop(0) for i in live if workers[i].replay}
    fresh = [i for i in live if i not in queries]
    if fresh:
        batches = [env_observation_to_batch(workers[i].observation, task, base.device) for i in fresh]
        batch = {key: sum((b[key] for b in batches), []) if key == "task" else torch.cat([b[key] for b in batches])
                 for key in batches[0]}
        latents = choose_latent(batch, [(workers[i].seed, len(workers[i].episode.queries)) for i in fresh])
        chunks = base.decode(batch, noise_param.to_chunk(latents.to(base.device))).cpu()
        queries.update({i: (latents[row].cpu(), chunks[row]) for row, i in enumerate(fresh)})
    return queries


def _run_chunks(envs, workers: list[WorkerSlot], queries: dict, n_action_steps: int, rewards: QueryRewards) -> list[int]:
    """Step every worker through the first H_q actions of its chunk (a worker whose episode
    ends mid-chunk, or that has none, is stepped on with its last action and not recorded);
    returns the workers whose episode ended."""
    actions = np.stack([np.asarray(w.observation["agent_pos"], dtype=np.float64) if w.observation is not None
                        else np.zeros(envs.single_action_space.shape) for w in workers])
    starts = {i: len(workers[i].episode.frames) for i in queries}
    outcome = {i: (False, False, False) for i in queries}
    running = set(queries)
    for t in range(n_action_steps):
        for i in running:
            actions[i] = queries[i][1][t].numpy()
        observations, _, terminated, truncated, info = envs.step(actions)
        for i in sorted(running):
            w = workers[i]
            end = bool(terminated[i] or truncated[i])
            success, severe = bool(info["is_success"][i]), bool(info["is_severe_failure"][i])
            w.episode.frames.append({"observation": w.observation, "action": actions[i].astype(np.float32),
                                     "success": success, "severe_failure": severe, "done": end})
            w.episode.record_progress({key: value[i] for key, value in info.get("progress", {}).items()})
            w.observation = worker_observation(observations, i)
            outcome[i] = (success, severe, bool(truncated[i]))
            if end:
                running.discard(i)
        if not running:
            break
    ended = []
    for i, (latent, chunk) in queries.items():
        w = workers[i]
        if end_query(w.episode, starts[i], latent, chunk, *outcome[i], rewards):
            w.episode.final_observation = w.observation
            ended.append(i)
    return ended


def make_vector_sim(task: str, image_size: int, workers: int, episode_length: int | None = None,
                    ) -> gym.vector.AsyncVectorEnv:
    """``workers`` piper sims in their own processes, for :func:`collect_in_parallel`."""
    return make_worker_envs(partial(make_sim, task, image_size, episode_length), workers)


def make_sim(task: str, image_size: int, episode_length: int | None = None) -> gym.Env:
    """The ``piper`` sim for collection: square camera images, the task's time-out unless
    ``episode_length`` is given."""
    import lerobot_imagine.envs  # noqa: F401  (registers piper/*)

    kwargs = {"observation_height": image_size, "observation_width": image_size}
    if episode_length is not None:
        kwargs["max_episode_steps"] = episode_length
    return gym.make(f"piper/{task.removesuffix('-v0')}-v0", **kwargs)


def query_noise_generator(seed: int, query: int) -> torch.Generator:
    """The generator of the base's noise at query ``query`` of the episode of seed ``seed``."""
    if not 0 <= query < QUERIES_PER_SEED:
        raise ValueError(f"An episode has at most {QUERIES_PER_SEED} queries with their own noise, got query {query}.")
    return torch.Generator().manual_seed(seed * QUERIES_PER_SEED + query)


def base_latent(noise_param: NoiseParameterization) -> ChooseLatent:
    """w ~ N(0, I) for each observation of the batch: the base policy alone.  Each draw comes
    from :func:`query_noise_generator` of its episode's seed and query, so an episode's noise
    is the same on one sim or N workers, after a worker restart, and in every run."""
    def choose(batch: dict, draws: list[tuple[int, int]]) -> torch.Tensor:
        return torch.stack([torch.randn(noise_param.latent_shape, generator=query_noise_generator(seed, query))
                            for seed, query in draws])
    return choose


def actor_latent(policy, deterministic: bool = False) -> ChooseLatent:
    """w from an ``imagine_rl`` policy's noise actor (sampled, as SAC collects, unless
    ``deterministic``)."""
    return lambda batch, draws: policy.sample_latent(batch, deterministic=deterministic)


def fill_buffer(buffer, task: str, run_episode: Callable[[int], CollectedEpisode], target: int, seed: int,
                desc: str = "episodes", stop: Callable[[list[CollectedEpisode]], bool] | None = None,
                ) -> list[CollectedEpisode]:
    """Add ``run_episode(seed)`` episodes to ``buffer`` (a ``ReplayBuffer``) until it holds
    ``target``, or ``stop(collected)`` says enough; episode i of the buffer uses seed
    ``seed + i`` and is durable as soon as it ends."""
    return fill_buffer_from(buffer, task, lambda seeds: map(run_episode, seeds), target, seed, desc, stop)


def fill_buffer_from(buffer, task: str, run_episodes: Callable[[range], Iterable[CollectedEpisode]], target: int,
                     seed: int, desc: str = "episodes", stop: Callable[[list[CollectedEpisode]], bool] | None = None,
                     ) -> list[CollectedEpisode]:
    """:func:`fill_buffer` with the episodes of the missing seeds from ``run_episodes(seeds)``,
    in seed order (one at a time, or :func:`collect_in_parallel` on N workers)."""
    collected: list[CollectedEpisode] = []
    start = buffer.frames.meta.total_episodes
    bar = tqdm(total=max(target - start, 0), desc=desc, unit="episode", disable=start >= target)
    seeds = range(seed + start, seed + target)
    for episode_seed, episode in zip(seeds, run_episodes(seeds)):
        buffer.add(episode, episode_seed, task)
        collected.append(episode)
        bar.update()
        bar.set_postfix(success=episode.success, ret=f"{episode.episode_return:.0f}")
        if stop is not None and stop(collected):
            break
    bar.close()
    return collected
