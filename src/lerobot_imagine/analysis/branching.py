"""Can a critic pick, among K candidate chunks, those that succeed? (the command line is
``lerobot-imagine branch-test``, :mod:`lerobot_imagine.commands.branching`)

Held-out states: the base runs ``prefix_queries`` VLA queries with N(0, I) noise from seeds
``seed``, ``seed + 1``, ... (a seed whose prefix already ends the episode is skipped) until
``states`` states are found.  At each, K candidate noises are decoded with the shared
prefix, ā_k = π(o, ε_k); each branch restores the state (``PiperEnv.snapshot`` /
``restore``), executes ā_k's first H_q actions, and the base continues with fresh N(0, I)
noise to the end of the episode.  The branches' outcomes (success, the return from the
branch point) do not depend on any critic, so they are rolled out once and every critic in
``critic_paths`` scores the same K candidates.  A critic is judged by

- AUC of its score against success, per state whose branches have both outcomes, averaged;
- Spearman's ρ of its score against the return, per state whose returns differ, averaged;
- the success of the branch it ranks first ("best of K by the critic"), against the mean of
  the K (a random pick) and the best of K in hindsight (the ceiling of any picker).

With ``continuations`` M ≥ 2 the base continues M times after each candidate, each time with
its own noise, so a candidate's success rate is estimated: hindsight then picks on M − 1
continuations and is scored on the one left out, and :func:`candidate_effect` compares the
spread of the candidates' success rates with what the continuations alone produce.  With
M = 1 a branch's outcome mixes the candidate with the luck of everything after it, and
"hindsight" picks both.

A critic is any ``score(observation, chunks, history) -> Tensor (K,)``: ``observation`` the
LeRobot batch of one at the branch point, ``chunks`` (K, H_a, A), ``history`` the
episode so far (a ``CollectedEpisode``; the world-model critic cuts its history from it).
:class:`ImagineRLCritic` is the one for an ``imagine_rl`` checkpoint (DSRL or world model).

    lerobot-imagine branch-test --base_policy_path=outputs/base/PressButton --task=PressButton \\
        --critic_paths='[outputs/dsrl/PressButton]' --states=20 --candidates=8 --seed=2000 \\
        --output_dir=outputs/branch_test/PressButton

Writes ``branch_test.md`` / ``.csv`` (one row per picker), ``branch_test_branches.csv`` (one
row per branch, with every critic's score) and ``branch_test.png`` to ``output_dir``.
"""

from __future__ import annotations

import csv
import itertools
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor
from tqdm import tqdm

from lerobot_imagine.confidence_intervals import wilson_interval
from lerobot_imagine.dataset_keys import OBS_TORQUE
from lerobot_imagine.frozen_bases import make_noise_parameterization, resolve_pretrained_path
from lerobot_imagine.policies.imagine_rl import ImagineRLPolicy
from lerobot_imagine.policies.imagine_rl.world_model_inputs import world_model_inputs
from lerobot_imagine.policies.vtlwm import VTLWMPolicy
from lerobot_imagine.rl.collect import CollectedEpisode, collect_episode, env_observation_to_batch, make_sim
from lerobot_imagine.rl.rewards import QueryRewards

from .steerability import NoiseSource, latent_source, noise_generator

Critic = Callable[[dict, Tensor, CollectedEpisode], Tensor]


class StartFromSnapshot(gym.Wrapper):
    """A ``PiperEnv`` whose ``reset`` restores a snapshot (the seed is ignored), so that
    ``collect_episode`` continues an episode from a branch point."""

    def __init__(self, env, snapshot):
        super().__init__(env)
        self.snapshot = snapshot

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        return self.env.restore(self.snapshot)


@dataclass
class BranchPoint:
    """A held-out state: its seed, the episode that reached it, the sim's snapshot there, the
    observation as a batch of one, and the control steps left before the time-out."""

    seed: int
    history: CollectedEpisode
    snapshot: object
    observation: dict
    steps_left: int


@dataclass
class BranchOutcome:
    success: bool
    severe_failure: bool
    #: Rewards from the branch point on: the candidate's query, then the base's.
    branch_return: float
    steps: int


def branch_points(piper, base, task: str, states: int, seed: int, prefix_queries: int, episode_length: int,
                  max_seeds: int) -> list[BranchPoint]:
    """The first ``states`` seeds from ``seed`` whose base prefix of ``prefix_queries``
    queries leaves the episode running."""
    noise_param = make_noise_parameterization("full_chunk", *base.noise_shape)
    prefix_steps = prefix_queries * base.n_action_steps
    if prefix_steps >= episode_length:
        raise ValueError(f"prefix_queries={prefix_queries} ({prefix_steps} steps) leaves nothing of an episode of "
                         f"{episode_length} steps; use fewer.")
    prefix_env = gym.wrappers.TimeLimit(piper, prefix_steps)
    points = []
    bar = tqdm(total=states, desc=f"{task} held-out states", unit="state")
    for candidate in range(seed, seed + max_seeds):
        episode = collect_episode(prefix_env, base, noise_param, latent_source(NoiseSource("normal"), noise_param,
                                                                         noise_generator(candidate, 0)),
                                  candidate, base.n_action_steps)
        if episode.success or episode.severe_failure:
            continue
        observation = env_observation_to_batch(episode.final_observation, piper.task_description, base.device)
        points.append(BranchPoint(candidate, episode, piper.snapshot(), observation, episode_length - prefix_steps))
        bar.update()
        if len(points) == states:
            break
    bar.close()
    if len(points) < states:
        raise RuntimeError(f"Only {len(points)} of seeds {seed}..{seed + max_seeds - 1} leave the episode running after "
                           f"{prefix_queries} base queries; {states} were asked for (raise max_seeds or lower "
                           f"prefix_queries).")
    return points


def run_branch(piper, base, point: BranchPoint, chunk: Tensor, generator: torch.Generator,
               rewards: QueryRewards = QueryRewards()) -> BranchOutcome:
    """Execute ``chunk``'s first H_q actions from ``point``, then the base to the end."""
    piper.restore(point.snapshot)
    steps, success, severe, terminated = 0, False, False, False
    for action in chunk[: base.n_action_steps].cpu().numpy():
        _, _, terminated, _, info = piper.step(action)
        steps += 1
        success, severe = info["is_success"], info["is_severe_failure"]
        if terminated or steps == point.steps_left:
            break
    truncated = not terminated and steps == point.steps_left
    reward, terminal = rewards(success, severe, truncated)
    if terminal or truncated:
        return BranchOutcome(success, severe, reward, steps)
    rest = gym.wrappers.TimeLimit(StartFromSnapshot(piper, piper.snapshot()), point.steps_left - steps)
    noise_param = make_noise_parameterization("full_chunk", *base.noise_shape)
    episode = collect_episode(rest, base, noise_param, latent_source(NoiseSource("normal"), noise_param, generator),
                              point.seed, base.n_action_steps, rewards)
    return BranchOutcome(episode.success, episode.severe_failure, reward + episode.episode_return,
                         steps + len(episode.frames))


class ImagineRLCritic:
    """The action critic of an ``imagine_rl`` checkpoint, Q̄_a(o, ā_k; h): with
    ``use_world_model=true`` the frozen VTLWM of its config encodes the episode's frames and
    the ``wm.*`` inputs are cut from those latents as the replay buffer's are."""

    def __init__(self, path: str, base, device: str = "cpu"):
        run = Path(path) / "train"
        checkpoint = resolve_pretrained_path(run if run.is_dir() else path)
        self.policy = ImagineRLPolicy.from_pretrained(checkpoint, base=base).to(device).eval()
        self.name = "Imagine-RL" if self.policy.config.use_world_model else "DSRL"
        self.device = device
        self.world_model = None
        if self.policy.config.use_world_model:
            world_model_path = resolve_pretrained_path(self.policy.config.world_model_path)
            self.world_model = VTLWMPolicy.from_pretrained(world_model_path).to(device).eval()

    @torch.no_grad()
    def world_model_inputs(self, history: CollectedEpisode, chunks: Tensor) -> dict[str, Tensor]:
        """``wm.*`` for K candidates at the end of ``history`` (its final observation)."""
        observations = [frame["observation"] for frame in history.frames] + [history.final_observation]
        frames = [env_observation_to_batch(o, "", self.device) for o in observations]
        images = {cam: torch.cat([f[cam] for f in frames]) for cam in self.world_model.cameras}
        latents = self.world_model.encode_observations(images, torch.cat([f[OBS_TORQUE] for f in frames]))
        # The branch point's own action is the candidate's, never read from here: a zero row.
        actions = torch.as_tensor(np.array([f["action"] for f in history.frames] + [np.zeros_like(
            history.frames[-1]["action"])]), dtype=torch.float32, device=self.device)
        frame_index = torch.arange(len(observations), device=self.device)
        rows = torch.full((len(chunks),), len(observations) - 1, device=self.device)
        return world_model_inputs(self.world_model, latents, actions, frame_index, rows,
                                  self.policy.config.world_model_horizon, chunks)

    @torch.no_grad()
    def __call__(self, observation: dict, chunks: Tensor, history: CollectedEpisode) -> Tensor:
        k = len(chunks)
        batch = {key: observation[key].to(self.device).expand(k, *observation[key].shape[1:])
                 for key in (*self.policy.config.cameras, OBS_STATE)}
        batch[ACTION] = chunks.to(self.device)
        if "task" in observation:
            batch["task"] = list(observation["task"]) * k
        if self.world_model is not None:
            batch.update(self.world_model_inputs(history, batch[ACTION]))
        return self.policy.executed_chunk_value(batch).cpu()


def auc(scores: Tensor, success: Tensor) -> float:
    """P(score of a successful branch > score of a failed one), ties counting half."""
    won, lost = scores[success], scores[~success]
    greater = (won[:, None] > lost[None, :]).float() + 0.5 * (won[:, None] == lost[None, :]).float()
    return float(greater.mean())


def spearman(scores: Tensor, returns: Tensor) -> float:
    """Spearman's ρ (average ranks for ties); 0 when the scores are all equal."""

    def ranks(values: Tensor) -> Tensor:
        order = values.double().argsort()
        rank = torch.empty_like(order, dtype=torch.float64)
        rank[order] = torch.arange(len(values), dtype=torch.float64)
        for value in values.unique():
            same = values == value
            rank[same] = rank[same].mean()
        return rank

    a, b = ranks(scores), ranks(returns)
    a, b = a - a.mean(), b - b.mean()
    denominator = float(a.norm() * b.norm())
    return float((a * b).sum()) / denominator if denominator > 0 else 0.0


def summarize(success: Tensor, returns: Tensor, scores: dict[str, Tensor]) -> list[dict]:
    """One row per picker over states × K candidates × M continuations (``success`` and
    ``returns`` (states, K, M), ``scores`` (states, K)): the mean of K (random pick), the best
    of K by each critic, and the best of K in hindsight.  With M = 1 hindsight picks by return
    (so success first), which also picks the luckiest continuation; with M ≥ 2 it picks by
    the mean return over M − 1 continuations and is scored on the one left out, which only
    a candidate that is better in itself can win."""
    states, k, m = success.shape
    flat = success.flatten(1)
    both = (flat.any(1) & ~flat.all(1)).tolist()
    candidate_returns = returns.mean(2)
    varied = (candidate_returns.max(1).values > candidate_returns.min(1).values).tolist()

    def row(picker: str, successes: float, trials: int, mean_return: float, ranking: Tensor | None = None) -> dict:
        low, high = wilson_interval(round(successes), trials)
        out = {"picker": picker, "success_rate": successes / trials, "ci_low": low, "ci_high": high,
               "successes": successes, "trials": trials, "mean_return": mean_return,
               "auc": float("nan"), "auc_states": sum(both), "spearman": float("nan"), "spearman_states": sum(varied)}
        if ranking is not None:
            aucs = [auc(ranking[i].repeat_interleave(m), flat[i]) for i in range(states) if both[i]]
            rhos = [spearman(ranking[i], candidate_returns[i]) for i in range(states) if varied[i]]
            out["auc"] = sum(aucs) / len(aucs) if aucs else float("nan")
            out["spearman"] = sum(rhos) / len(rhos) if rhos else float("nan")
        return out

    rows = [row(f"mean of {k} (random pick)", float(success.sum()), states * k * m, float(returns.mean()))]
    every = torch.arange(states)
    for name, score in scores.items():
        picked = score.argmax(1)
        rows.append(row(f"best of {k} by {name}", float(success[every, picked].sum()), states * m,
                        float(returns[every, picked].mean()), score))
    if m == 1:
        best = returns[..., 0].argmax(1)
        rows.append(row(f"best of {k} in hindsight", float(flat.any(1).sum()), states,
                        float(returns[every, best, 0].mean())))
        return rows
    won, got = 0.0, 0.0
    for left_out in range(m):
        kept = [j for j in range(m) if j != left_out]
        best = returns[:, :, kept].mean(2).argmax(1)
        won += float(success[every, best, left_out].sum())
        got += float(returns[every, best, left_out].sum())
    rows.append(row(f"best of {k} in hindsight (left-out continuation)", won, states * m, got / (states * m)))
    return rows


def candidate_effect(success: Tensor, returns: Tensor) -> dict[str, float]:
    """How much of the branches' spread the candidates themselves explain, from M ≥ 2
    continuations per candidate (``success``, ``returns`` (states, K, M)), over the states
    whose branches differ:

    - ``success_variance`` / ``success_variance_expected``: the variance of the
      per-candidate success rate across the K candidates, and what the continuations alone
      give it if every candidate of a state had the state's rate, p(1 − p)/M;
    - ``return_f``: the one-way ANOVA F of the returns (mean square between candidates over
      the mean square between continuations of a candidate); about 1 when the candidate
      does not matter."""
    states, k, m = success.shape
    if m < 2:
        raise ValueError(f"The candidates' own effect needs at least 2 continuations per candidate, got {m}.")
    rates = success.double().mean(2)
    observed = expected = between = within = 0.0
    counted = 0
    for i in range(states):
        if returns[i].max() == returns[i].min():
            continue
        counted += 1
        p = float(rates[i].mean())
        observed += float(rates[i].var())
        expected += p * (1 - p) / m
        between += m * float(returns[i].mean(1).var())
        within += float(returns[i].var(1).mean())
    if counted == 0:
        return {"states": 0, "success_variance": float("nan"), "success_variance_expected": float("nan"),
                "return_f": float("nan")}
    return {"states": counted, "success_variance": observed / counted,
            "success_variance_expected": expected / counted,
            "return_f": between / within if within > 0 else float("inf")}


def markdown_table(rows: list[dict]) -> str:
    def number(value: float, digits: int = 2) -> str:
        return "–" if value != value else f"{value:.{digits}f}"

    lines = ["| picker | success | 95 % interval | successes / trials | mean return | AUC (states) | "
             "Spearman ρ (states) |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['picker']} | {100 * r['success_rate']:.0f} % | {100 * r['ci_low']:.0f}–{100 * r['ci_high']:.0f} % "
              f"| {r['successes']:.0f} / {r['trials']} | {r['mean_return']:.1f} | {number(r['auc'])} ({r['auc_states']}) "
              f"| {number(r['spearman'])} ({r['spearman_states']}) |" for r in rows]
    return "\n".join(lines) + "\n"


def plot(success: Tensor, scores: dict[str, Tensor], path: Path, title: str) -> None:
    """Left: held-out states by successful branches out of K · M; then per critic, each
    candidate's score (standardized per state) against its state, coloured by its success
    rate over the continuations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    states, k, m = success.shape
    fig, axes = plt.subplots(1, 1 + len(scores), figsize=(3.4 * (1 + len(scores)), 3.0), squeeze=False)
    axes = axes[0]
    axes[0].bar(range(k * m + 1), torch.bincount(success.flatten(1).sum(1), minlength=k * m + 1).tolist(),
                color="tab:blue", alpha=0.7)
    axes[0].set(xlabel=f"successful branches out of {k * m}", ylabel="held-out states")
    axes[0].yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    rates = success.float().mean(2)
    for ax, (name, score) in zip(axes[1:], scores.items(), strict=True):
        standardized = (score - score.mean(1, keepdim=True)) / (score.std(1, keepdim=True) + 1e-6)
        rows = torch.arange(states)[:, None].expand(-1, k)
        dots = ax.scatter(standardized.flatten(), rows.flatten(), s=14, c=rates.flatten(), cmap="RdYlGn", vmin=0,
                          vmax=1, alpha=0.9)
        ax.set(xlabel=f"{name} score, standardized per state", ylabel="held-out state")
        fig.colorbar(dots, ax=ax, label="candidate's success rate")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


@dataclass
class BranchTestConfig:
    #: The frozen base: a ``flow_base`` (or pi0, ...) run folder, checkpoint or hub id.
    base_policy_path: str = "outputs/base/PressButton"
    task: str = "PressButton"
    #: ``imagine_rl`` runs or checkpoints whose action critics score the candidates (none:
    #: only the branches' spread, with the hindsight ceiling).
    critic_paths: list[str] = field(default_factory=list)
    #: Held-out states: the first ``states`` seeds from ``seed`` whose prefix of
    #: ``prefix_queries`` base queries leaves the episode running (at most ``max_seeds`` tried).
    states: int = 20
    seed: int = 2000
    prefix_queries: int = 3
    max_seeds: int = 200
    #: K candidate noises per state, drawn from this noise source (see ``steerability``).
    candidates: int = 8
    candidate_noise: str = "normal"
    #: M rollouts of the base after each candidate's first H_q actions, each with its own
    #: noise.  With M ≥ 2 each candidate's success rate is estimated, hindsight picks on M − 1
    #: continuations and is scored on the one left out, and the tables say how much of the
    #: branches' spread the candidates explain (M = 1 cannot tell a better candidate from a
    #: luckier continuation).
    continuations: int = 1
    image_size: int = 64
    #: Control steps per episode, prefix included (default: the task's time-out).
    episode_length: int | None = None
    output_dir: Path = Path("outputs/branch_test")
    device: str = "cpu"

    def __post_init__(self):
        if self.states < 1 or self.candidates < 2 or self.prefix_queries < 1 or self.continuations < 1:
            raise ValueError(f"states, prefix_queries and continuations must be >= 1 and candidates >= 2; got "
                             f"{self.states}, {self.prefix_queries}, {self.continuations} and {self.candidates}.")
        NoiseSource.parse(self.candidate_noise)


@dataclass
class BranchResults:
    points: list[BranchPoint]
    #: (states, K, M) per branch: K candidates, M continuations each.
    success: Tensor
    severe_failure: Tensor
    returns: Tensor
    steps: Tensor
    #: Critic name → (states, K) scores of the candidates.
    scores: dict[str, Tensor]


def run_branch_test(cfg: BranchTestConfig, base, critics: dict[str, Critic]) -> BranchResults:
    env = make_sim(cfg.task, cfg.image_size, cfg.episode_length)
    piper = env.unwrapped
    points = branch_points(piper, base, cfg.task, cfg.states, cfg.seed, cfg.prefix_queries,
                           env.spec.max_episode_steps, cfg.max_seeds)
    source = NoiseSource.parse(cfg.candidate_noise)
    noise_param = source.parameterization(*base.noise_shape)
    outcomes: list[list[list[BranchOutcome]]] = []
    scores: dict[str, list[Tensor]] = {name: [] for name in critics}
    k, m = cfg.candidates, cfg.continuations
    bar = tqdm(total=len(points) * k * m, desc=f"{cfg.task} branches", unit="branch")
    for point in points:
        latents = source.sample((cfg.candidates, *noise_param.latent_shape), noise_generator(point.seed, 1))
        chunks = base.decode(point.observation, noise_param.to_chunk(latents)[None])[0]
        for name, critic in critics.items():
            scores[name].append(critic(point.observation, chunks, point.history).reshape(-1).float().cpu())
        row = [[] for _ in range(k)]
        for continuation in range(m):
            for candidate in range(k):
                generator = noise_generator(point.seed, 2 + continuation * k + candidate)
                row[candidate].append(run_branch(piper, base, point, chunks[candidate], generator))
                bar.update()
            bar.set_postfix(state=point.seed, success=f"{sum(b.success for r in row for b in r)}/{k * (continuation + 1)}")
        outcomes.append(row)
    bar.close()
    env.close()

    def table(attribute: str, dtype: torch.dtype) -> Tensor:
        return torch.tensor([[[getattr(b, attribute) for b in branches] for branches in row] for row in outcomes],
                            dtype=dtype)

    return BranchResults(points, table("success", torch.bool), table("severe_failure", torch.bool),
                         table("branch_return", torch.float64), table("steps", torch.long),
                         {name: torch.stack(values) for name, values in scores.items()})


def effect_line(effect: dict[str, float]) -> str:
    return (f"Over {effect['states']} states whose branches differ, the per-candidate success rate varies by "
            f"{effect['success_variance']:.3f} across candidates against {effect['success_variance_expected']:.3f} "
            f"from the continuations alone; returns: F = {effect['return_f']:.2f} (about 1 when the candidate "
            f"does not matter).")


def write_outputs(cfg: BranchTestConfig, results: BranchResults, rows: list[dict]) -> str:
    cfg.output_dir.mkdir(parents=True, exist_ok=True)
    table = markdown_table(rows)
    if cfg.continuations > 1:
        table += "\n" + effect_line(candidate_effect(results.success, results.returns)) + "\n"
    (cfg.output_dir / "branch_test.md").write_text(table)
    with (cfg.output_dir / "branch_test.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    with (cfg.output_dir / "branch_test_branches.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["state_seed", "candidate", "continuation", "success", "severe_failure", "branch_return",
                         "steps", *(f"score_{name}" for name in results.scores)])
        states, candidates, continuations = results.success.shape
        for i, k, j in itertools.product(range(states), range(candidates), range(continuations)):
            writer.writerow([results.points[i].seed, k, j, bool(results.success[i, k, j]),
                             bool(results.severe_failure[i, k, j]), float(results.returns[i, k, j]),
                             int(results.steps[i, k, j]), *(float(score[i, k]) for score in results.scores.values())])
    plot(results.success, results.scores, cfg.output_dir / "branch_test.png",
         f"{cfg.task}: {len(results.points)} held-out states × K = {cfg.candidates} candidates × "
         f"{cfg.continuations} continuation(s)")
    return table
