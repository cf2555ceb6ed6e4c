"""Do the action critics tell success from failure? (the command line is
``lerobot-imagine critic-discrimination``, :mod:`lerobot_imagine.commands.critic_discrimination`)

The paper's "Critic Discrimination" analysis.  Per task, the Imagine-RL and the DSRL critic
score the same executed chunks ā_t of the same held-out trajectories (10 successful, 10
failed): Q̄ = mean over the ensemble of Q_a(o_t, ā_t; h_t), where Imagine-RL also sees the
VTLWM's features and DSRL does not.  Their raw values need not share a scale, so each
critic is standardized within the task over every query-step value of both outcome sets,
Q̃ = (Q̄ − μ) / (σ + ε); each trajectory contributes Q̃ at its final query step, and

    ΔQ = E[Q̃ | success] − E[Q̃ | failure].

The held-out trajectories are a replay buffer of their own (``held_out``), collected here
when it lacks enough of either outcome (by the actor, the base or the noisy scripted
expert), with seeds far from the training ones.

    lerobot-imagine critic-discrimination --tasks='[PressButton]' \\
        --imagine_rl=outputs/imagine_rl/{task} --dsrl=outputs/dsrl/{task} --held_out=outputs/held_out/{task}

Writes ``critic_discrimination.md`` / ``.csv`` (ΔQ per task and critic) and
``critic_discrimination.png`` (box plot of the final-step values) to ``output_dir``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
from lerobot.datasets import LeRobotDataset
from safetensors.torch import load_file

from lerobot_imagine.dataset_keys import WM_PREFIX
from lerobot_imagine.frozen_bases import resolve_pretrained_path
from lerobot_imagine.policies.imagine_rl import ImagineRLPolicy
from lerobot_imagine.policies.vtlwm import VTLWMPolicy
from lerobot_imagine.rl.buffer import ReplayBuffer, transition_episodes
from lerobot_imagine.rl.collect import (
    actor_latent,
    base_latent,
    collect_episode,
    collect_expert_episode,
    fill_buffer,
    make_sim,
)
from lerobot_imagine.rl.prepare import prepare_world_model_inputs

CRITICS = ("DSRL", "Imagine-RL")


def standardized_final_values(values: list[torch.Tensor], eps: float = 1e-6) -> torch.Tensor:
    """One critic's query-step values of each trajectory → Q̃ at each one's final query
    step, standardized over all the values given."""
    every = torch.cat(values)
    mean, std = every.mean(), every.std(unbiased=False)
    return torch.stack([(v[-1] - mean) / (std + eps) for v in values])


def delta_q(final: torch.Tensor, success: torch.Tensor) -> float:
    """ΔQ = E[Q̃ | success] − E[Q̃ | failure]."""
    success = success.bool()
    if success.all() or not success.any():
        raise ValueError("ΔQ needs trajectories of both outcomes; got only "
                         f"{'successes' if success.all() else 'failures'}.")
    return float(final[success].mean() - final[~success].mean())


@dataclass
class CriticDiscriminationConfig:
    tasks: list[str] = field(default_factory=lambda: ["PressButton"])
    #: The two runs (``lerobot-imagine train`` output folders, ``lerobot-train`` runs or
    #: checkpoints); ``{task}`` is replaced by each task's name.
    imagine_rl: str = "outputs/imagine_rl/{task}"
    dsrl: str = "outputs/dsrl/{task}"
    #: The held-out replay buffer of each task.
    held_out: str = "outputs/held_out/{task}"
    #: Trajectories of each outcome analysed (the paper: 10 and 10).
    per_outcome: int = 10
    #: Collect at most this many held-out episodes while either outcome is short (0: none).
    collect_episodes: int = 100
    #: Who acts in the held-out episodes: ``imagine_rl`` or ``dsrl`` (their noise actor,
    #: sampling), ``base`` (w ~ N(0, I)), or ``expert`` (the scripted expert with
    #: ``expert_noise``, whose chunk is the next 30 actions it took: both outcomes even
    #: when the policies rarely succeed).
    collect_with: str = "imagine_rl"
    expert_noise: float = 1.0
    image_size: int = 64
    episode_length: int | None = None
    #: Held-out episode i uses seed ``seed + i`` (far from the training buffers' seeds).
    seed: int = 100_000
    output_dir: Path = Path("outputs/critic_discrimination")
    device: str = "cpu"

    def __post_init__(self):
        if self.collect_with not in ("imagine_rl", "dsrl", "base", "expert"):
            raise ValueError(f"collect_with must be imagine_rl, dsrl, base or expert; got {self.collect_with!r}.")


def load_critic(path: str, device: str):
    run = Path(path) / "train"
    policy = ImagineRLPolicy.from_pretrained(resolve_pretrained_path(run if run.is_dir() else path))
    return policy.to(device).eval()


def trajectories(buffer_root: Path) -> tuple[LeRobotDataset, dict[int, list[int]], dict[int, bool]]:
    """The held-out transitions, the rows of each episode (in order) and its outcome."""
    transitions, episodes = transition_episodes(buffer_root)
    return (transitions, {e: v["rows"] for e, v in episodes.items()},
            {e: v["success"] for e, v in episodes.items()})


@torch.no_grad()
def score(policy, transitions: LeRobotDataset, rows: list[int], world_model_inputs: dict | None,
          batch_size: int = 64) -> torch.Tensor:
    """Q̄ of the executed chunk at each of ``rows`` (transition rows of the held-out buffer)."""
    values = []
    device = policy.log_temperature.device
    if policy.config.use_world_model:
        order = {int(index): k for k, index in enumerate(world_model_inputs["index"])}
    for start in range(0, len(rows), batch_size):
        items = [transitions[i] for i in rows[start:start + batch_size]]
        batch = {key: torch.stack([item[key] for item in items]).to(device)
                 for key in items[0] if isinstance(items[0][key], torch.Tensor)}
        if policy.config.use_world_model:
            picked = torch.tensor([order[int(i)] for i in batch["index"]])
            batch.update({k: v[picked].to(device) for k, v in world_model_inputs.items()
                          if k.startswith(WM_PREFIX)})
        values.append(policy.executed_chunk_value(batch).cpu())
    return torch.cat(values)


def held_out_buffer(cfg: CriticDiscriminationConfig, task: str, critics: dict) -> Path:
    """The task's held-out buffer, topped up by :func:`collect_held_out` with the base and the
    noise of the critic ``collect_with`` names."""
    actor = critics["Imagine-RL" if cfg.collect_with == "imagine_rl" else "DSRL"]
    choose = None if cfg.collect_with in ("base", "expert") else actor_latent(actor)
    return collect_held_out(cfg, task, actor.base, actor.noise_param, choose)


def collect_held_out(cfg: CriticDiscriminationConfig, task: str, base, noise_param, choose=None) -> Path:
    """Top up the task's held-out buffer until it has ``per_outcome`` trajectories of each
    outcome (or ``collect_episodes`` new episodes were tried), acting as ``collect_with``
    says: the scripted expert, the base with w ~ N(0, I), or ``choose`` (a policy's
    latents) through ``base``."""
    root = Path(cfg.held_out.format(task=task))
    if cfg.collect_episodes <= 0:
        return root
    env = make_sim(task, cfg.image_size, cfg.episode_length)
    buffer = ReplayBuffer.open(root, list(env.unwrapped.cameras), (cfg.image_size, cfg.image_size, 3),
                               noise_param.latent_shape, base.noise_shape)
    have = trajectories(root)[2] if buffer.transitions.meta.total_episodes else {}
    counts = [sum(have.values()), len(have) - sum(have.values())]

    def enough(collected) -> bool:
        successes = counts[0] + sum(e.success for e in collected)
        failures = counts[1] + sum(not e.success for e in collected)
        return min(successes, failures) >= cfg.per_outcome

    if min(counts) < cfg.per_outcome:
        if cfg.collect_with == "expert":
            def run_episode(seed: int):
                return collect_expert_episode(env, seed, cfg.expert_noise, base.n_action_steps, base.chunk_size)
        else:
            if choose is None and cfg.collect_with != "base":
                raise ValueError(f"collect_with={cfg.collect_with!r} acts with a noise actor: pass its latents.")
            choose = base_latent(noise_param) if cfg.collect_with == "base" else choose

            def run_episode(seed: int):
                return collect_episode(env, base, noise_param, choose, seed, base.n_action_steps)

        fill_buffer(buffer, env.unwrapped.task_description, run_episode, len(have) + cfg.collect_episodes,
                    cfg.seed, desc=f"{task} held-out episodes", stop=enough)
    buffer.close()
    env.close()
    return root


def analyse_task(cfg: CriticDiscriminationConfig, task: str) -> dict:
    critics = {"DSRL": load_critic(cfg.dsrl.format(task=task), cfg.device),
               "Imagine-RL": load_critic(cfg.imagine_rl.format(task=task), cfg.device)}
    for name, use in (("DSRL", False), ("Imagine-RL", True)):
        if critics[name].config.use_world_model != use:
            raise ValueError(f"The {name} run of {task} has use_world_model={not use}; expected {use}.")
    root = held_out_buffer(cfg, task, critics)
    transitions, rows, success = trajectories(root)
    chosen = ([e for e in sorted(rows) if success[e]][:cfg.per_outcome]
              + [e for e in sorted(rows) if not success[e]][:cfg.per_outcome])
    outcome = torch.tensor([success[e] for e in chosen])
    if outcome.all() or not outcome.any():
        raise ValueError(f"{task}: the held-out buffer {root} has {int(outcome.sum())} successful and "
                         f"{int((~outcome).sum())} failed trajectories; ΔQ needs both (raise collect_episodes).")
    world_model_path = resolve_pretrained_path(critics["Imagine-RL"].config.world_model_path)
    world_model = VTLWMPolicy.from_pretrained(world_model_path).to(cfg.device)
    inputs = load_file(str(prepare_world_model_inputs(root, world_model)))
    result = {"task": task, "successes": int(outcome.sum()), "failures": int((~outcome).sum()), "final": {}}
    for name, policy in critics.items():
        values = score(policy, transitions, [r for e in chosen for r in rows[e]], inputs)
        per_episode = list(values.split([len(rows[e]) for e in chosen]))
        final = standardized_final_values(per_episode)
        result["final"][name] = (final, outcome)
        result[name] = delta_q(final, outcome)
    print(f"{task}: ΔQ DSRL {result['DSRL']:.3f}, Imagine-RL {result['Imagine-RL']:.3f} "
          f"({result['successes']} successful, {result['failures']} failed held-out trajectories)", flush=True)
    return result


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(3.6 * len(results), 3.6), squeeze=False)
    for ax, result in zip(axes[0], results, strict=True):
        groups, labels, colours = [], [], []
        for name, colour in zip(CRITICS, ("tab:gray", "tab:blue"), strict=True):
            final, outcome = result["final"][name]
            for label, mask in (("succ.", outcome), ("fail", ~outcome)):
                groups.append(final[mask].numpy())
                labels.append(f"{name}\n{label}")
                colours.append(colour)
        boxes = ax.boxplot(groups, patch_artist=True, widths=0.6)
        for patch, colour in zip(boxes["boxes"], colours, strict=True):
            patch.set(facecolor=colour, alpha=0.35)
        for i, values in enumerate(groups, start=1):
            ax.scatter(torch.full((len(values),), float(i)) + torch.linspace(-0.12, 0.12, len(values)), values,
                       s=10, color=colours[i - 1], zorder=3)
        ax.set_xticks(range(1, len(labels) + 1), labels, fontsize=7)
        ax.set_title(f"{result['task']}: ΔQ {result['DSRL']:.2f} → {result['Imagine-RL']:.2f}", fontsize=9)
        ax.set_ylabel("standardized Q at the final query step")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
