"""Run one episode of the simulator in VLA queries: at every query a noise source picks
the latent w, the frozen base decodes a chunk ā = π0(o, ε(w)) and its first H_q actions
are executed.  Both streams come back: every control step (for the world model and its
per-frame latents) and every query (the RL transitions)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch
from lerobot.utils.constants import OBS_IMAGES, OBS_STATE
from tqdm import tqdm

from lerobot_imagine.base_policies import FrozenNoiseSteerablePolicy, NoiseParameterization
from lerobot_imagine.policies.vtlwm.configuration_vtlwm import TORQUE_KEY

from .rewards import QueryRewards


def env_observation_to_batch(observation: dict, task: str, device: torch.device | str = "cpu") -> dict:
    """A PiperEnv observation as a LeRobot batch of one: images (1, 3, H, W) in [0, 1],
    state and torque (1, 14), and the task string."""
    batch = {
        f"{OBS_IMAGES}.{camera}": torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float() / 255
        for camera, image in observation.get("pixels", {}).items()
    }
    batch[OBS_STATE] = torch.from_numpy(observation["agent_pos"])[None].float()
    batch[TORQUE_KEY] = torch.from_numpy(observation["torque"])[None].float()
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

    @property
    def episode_return(self) -> float:
        return float(sum(q["reward"] for q in self.queries))


@torch.no_grad()
def collect_episode(env, base: FrozenNoiseSteerablePolicy, noise: NoiseParameterization,
                    choose_latent: Callable[[dict], torch.Tensor], seed: int, n_action_steps: int = 10,
                    rewards: QueryRewards = QueryRewards()) -> CollectedEpisode:
    """``choose_latent(batch) -> w`` of shape (1, *noise.latent_shape): ``torch.randn`` for
    the base alone (w ~ N(0, I)), the actor for the RL rounds."""
    observation, _ = env.reset(seed=seed)
    task = env.unwrapped.task_description
    episode = CollectedEpisode()
    done = False
    while not done:
        batch = env_observation_to_batch(observation, task, base.device)
        latent = choose_latent(batch)
        chunk = base.decode(batch, noise.to_chunk(latent.to(base.device)))[0].cpu()
        start = len(episode.frames)
        success = severe = truncated = False
        for action in chunk[:n_action_steps].numpy():
            next_observation, _, terminated, truncated, info = env.step(action)
            episode.frames.append({"observation": observation, "action": action, "success": info["is_success"],
                                   "severe_failure": info["is_severe_failure"], "done": terminated or truncated})
            observation = next_observation
            success, severe = info["is_success"], info["is_severe_failure"]
            if terminated or truncated:
                break
        reward, terminal = rewards(success, severe, truncated and not (success or severe))
        done = terminal or truncated
        episode.queries.append({"frame_index": start, "steps": len(episode.frames) - start,
                                "latent": latent[0].cpu(), "chunk": chunk, "reward": reward, "terminal": terminal,
                                "truncated": truncated and not terminal, "success": success, "severe_failure": severe})
    episode.success, episode.severe_failure = success, severe
    episode.final_observation = observation
    return episode


def collect_expert_episode(env, seed: int, noise: float = 0.0, n_action_steps: int = 10, chunk_size: int = 30,
                           rewards: QueryRewards = QueryRewards()) -> CollectedEpisode:
    """One episode of the task's scripted expert (``noise`` > 0 makes it fail often), stored
    like a steered one: queries of ``n_action_steps`` control steps whose chunk ā is the next
    ``chunk_size`` actions the expert took (the last one repeated past the end) and whose
    latent is zero.  Held-out trajectories of both outcomes for the critic analysis."""
    observation, _ = env.reset(seed=seed)
    expert = env.unwrapped.make_expert(noise=noise, seed=seed)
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


def make_sim(task: str, image_size: int, episode_length: int | None = None) -> gym.Env:
    """The ``piper`` sim for collection: square camera images, the task's time-out unless
    ``episode_length`` is given."""
    import lerobot_imagine.envs  # noqa: F401  (registers piper/*)

    kwargs = {"observation_height": image_size, "observation_width": image_size}
    if episode_length is not None:
        kwargs["max_episode_steps"] = episode_length
    return gym.make(f"piper/{task.removesuffix('-v0')}-v0", **kwargs)


def base_latent(noise: NoiseParameterization) -> Callable[[dict], torch.Tensor]:
    """w ~ N(0, I): the base policy alone."""
    return lambda batch: torch.randn(1, *noise.latent_shape)


def actor_latent(policy, deterministic: bool = False) -> Callable[[dict], torch.Tensor]:
    """w from an ``imagine_rl`` policy's noise actor (sampled, as SAC collects, unless
    ``deterministic``)."""
    return lambda batch: policy.sample_latent(batch, deterministic=deterministic)


def fill_buffer(buffer, task: str, run_episode: Callable[[int], CollectedEpisode], target: int, seed: int,
                desc: str = "episodes", stop: Callable[[list[CollectedEpisode]], bool] | None = None,
                ) -> list[CollectedEpisode]:
    """Add ``run_episode(seed)`` episodes to ``buffer`` (a ``ReplayBuffer``) until it holds
    ``target``, or ``stop(collected)`` says enough; episode i of the buffer uses seed
    ``seed + i`` and is durable as soon as it ends."""
    collected: list[CollectedEpisode] = []
    start = buffer.frames.meta.total_episodes
    bar = tqdm(range(start, target), desc=desc, unit="episode", disable=start >= target)
    for i in bar:
        episode = run_episode(seed + i)
        buffer.add(episode, seed + i, task)
        collected.append(episode)
        bar.set_postfix(success=episode.success, ret=f"{episode.episode_return:.0f}")
        if stop is not None and stop(collected):
            break
    return collected
