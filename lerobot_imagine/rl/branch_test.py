"""``lerobot-imagine branch-test``: can a critic pick, among K candidate chunks, those that succeed?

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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import gymnasium as gym
import numpy as np
import torch
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor
from tqdm import tqdm

from lerobot_imagine.base_policies import load_frozen_base, make_noise_parameterization, resolve_pretrained_path
from lerobot_imagine.confidence_intervals import wilson_interval
from lerobot_imagine.policies.vtlwm.configuration_vtlwm import TORQUE_KEY

from .collect import CollectedEpisode, collect_episode, env_observation_to_batch, make_sim
from .rewards import QueryRewards
from .steerability import NoiseSource, latent_source, noise_generator
from .world_model_inputs import world_model_inputs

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
    noise = make_noise_parameterization("full_chunk", *base.noise_shape)
    prefix_steps = prefix_queries * base.n_action_steps
    if prefix_steps >= episode_length:
        raise ValueError(f"prefix_queries={prefix_queries} ({prefix_steps} steps) leaves nothing of an episode of "
                         f"{episode_length} steps; use fewer.")
    prefix_env = gym.wrappers.TimeLimit(piper, prefix_steps)
    points = []
    bar = tqdm(total=states, desc=f"{task} held-out states", unit="state")
    for candidate in range(seed, seed + max_seeds):
        episode = collect_episode(prefix_env, base, noise, latent_source(NoiseSource("normal"), noise,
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
    noise = make_noise_parameterization("full_chunk", *base.noise_shape)
    episode = collect_episode(rest, base, noise, latent_source(NoiseSource("normal"), noise, generator), point.seed,
                              base.n_action_steps, rewards)
    return BranchOutcome(episode.success, episode.severe_failure, reward + episode.episode_return,
                         steps + len(episode.frames))


class ImagineRLCritic:
    """The action critic of an ``imagine_rl`` checkpoint, Q̄_a(o, ā_k; h): with
    ``use_world_model=true`` the frozen VTLWM of its config encodes the episode's frames and
    the ``wm.*`` inputs are cut from those latents as the replay buffer's are."""

    def __init__(self, path: str, base, device: str = "cpu"):
        from lerobot_imagine.policies.imagine_rl import ImagineRLPolicy

        run = Path(path) / "train"
        checkpoint = resolve_pretrained_path(run if run.is_dir() else path)
        self.policy = ImagineRLPolicy.from_pretrained(checkpoint, base=base).to(device).eval()
        self.name = "Imagine-RL" if self.policy.config.use_world_model else "DSRL"
        self.device = device
        self.world_model = None
        if self.policy.config.use_world_model:
            from lerobot_imagine.policies.vtlwm import VTLWMPolicy

            world_model_path = resolve_pretrained_path(self.policy.config.world_model_path)
            self.world_model = VTLWMPolicy.from_pretrained(world_model_path).to(device).eval()

    @torch.no_grad()
    def world_model_inputs(self, history: CollectedEpisode, chunks: Tensor) -> dict[str, Tensor]:
        """``wm.*`` for K candidates at the end of ``history`` (its final observation)."""
        observations = [frame["observation"] for frame in history.frames] + [history.final_observation]
        frames = [env_observation_to_batch(o, "", self.device) for o in observations]
        images = {cam: torch.cat([f[cam] for f in frames]) for cam in self.world_model.cameras}
        latents = self.world_model.encode_observations(images, torch.cat([f[TORQUE_KEY] for f in frames]))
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
    """One row per picker over states × K branches: the mean of K (random pick), the best of K
    by each critic, and the best of K in hindsight (by return, so success first)."""
    states, k = success.shape
    both = (success.any(1) & ~success.all(1)).tolist()
    varied = (returns.max(1).values > returns.min(1).values).tolist()

    def row(picker: str, successes: float, trials: int, mean_return: float, ranking: Tensor | None = None) -> dict:
        low, high = wilson_interval(round(successes), trials)
        out = {"picker": picker, "success_rate": successes / trials, "ci_low": low, "ci_high": high,
               "successes": successes, "trials": trials, "mean_return": mean_return,
               "auc": float("nan"), "auc_states": sum(both), "spearman": float("nan"), "spearman_states": sum(varied)}
        if ranking is not None:
            aucs = [auc(ranking[i], success[i]) for i in range(states) if both[i]]
            rhos = [spearman(ranking[i], returns[i]) for i in range(states) if varied[i]]
            out["auc"] = sum(aucs) / len(aucs) if aucs else float("nan")
            out["spearman"] = sum(rhos) / len(rhos) if rhos else float("nan")
        return out

    rows = [row(f"mean of {k} (random pick)", float(success.sum()), states * k, float(returns.mean()))]
    for name, score in scores.items():
        picked = score.argmax(1)
        pick = torch.arange(states)
        rows.append(row(f"best of {k} by {name}", float(success[pick, picked].sum()), states,
                        float(returns[pick, picked].mean()), score))
    best = returns.argmax(1)
    rows.append(row(f"best of {k} in hindsight", float(success.any(1).sum()), states,
                    float(returns[torch.arange(states), best].mean())))
    return rows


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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    states, k = success.shape
    fig, axes = plt.subplots(1, 1 + len(scores), figsize=(3.4 * (1 + len(scores)), 3.0), squeeze=False)
    axes = axes[0]
    axes[0].bar(range(k + 1), torch.bincount(success.sum(1), minlength=k + 1).tolist(), color="tab:blue", alpha=0.7)
    axes[0].set(xlabel="successful branches out of K", ylabel="held-out states", xticks=range(k + 1))
    axes[0].yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    for ax, (name, score) in zip(axes[1:], scores.items(), strict=True):
        standardized = (score - score.mean(1, keepdim=True)) / (score.std(1, keepdim=True) + 1e-6)
        rows = torch.arange(states)[:, None].expand(-1, k)
        for outcome, colour, label in ((True, "tab:green", "success"), (False, "tab:red", "failure")):
            mask = success == outcome
            ax.scatter(standardized[mask], rows[mask], s=12, color=colour, label=label, alpha=0.8)
        ax.set(xlabel=f"{name} score, standardized per state", ylabel="held-out state")
        ax.legend(fontsize=7)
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
    image_size: int = 64
    #: Control steps per episode, prefix included (default: the task's time-out).
    episode_length: int | None = None
    output_dir: Path = Path("outputs/branch_test")
    device: str = "cpu"

    def __post_init__(self):
        if self.states < 1 or self.candidates < 2 or self.prefix_queries < 1:
            raise ValueError(f"states and prefix_queries must be >= 1 and candidates >= 2; got {self.states}, "
                             f"{self.prefix_queries} and {self.candidates}.")
        NoiseSource.parse(self.candidate_noise)


@dataclass
class BranchResults:
    points: list[BranchPoint]
    #: (states, K) per branch.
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
    noise = source.parameterization(*base.noise_shape)
    outcomes: list[list[BranchOutcome]] = []
    scores: dict[str, list[Tensor]] = {name: [] for name in critics}
    bar = tqdm(total=len(points) * cfg.candidates, desc=f"{cfg.task} branches", unit="branch")
    for point in points:
        latents = source.sample((cfg.candidates, *noise.latent_shape), noise_generator(point.seed, 1))
        chunks = base.decode(point.observation, noise.to_chunk(latents)[None])[0]
        for name, critic in critics.items():
            scores[name].append(critic(point.observation, chunks, point.history).reshape(-1).float().cpu())
        row = []
        for k in range(cfg.candidates):
            row.append(run_branch(piper, base, point, chunks[k], noise_generator(point.seed, 2 + k)))
            bar.update()
            bar.set_postfix(state=point.seed, success=f"{sum(b.success for b in row)}/{len(row)}")
        outcomes.append(row)
    bar.close()
    env.close()

    def table(attribute: str, dtype: torch.dtype) -> Tensor:
        return torch.tensor([[getattr(b, attribute) for b in row] for row in outcomes], dtype=dtype)

    return BranchResults(points, table("success", torch.bool), table("severe_failure", torch.bool),
                         table("branch_return", torch.float64), table("steps", torch.long),
                         {name: torch.stack(values) for name, values in scores.items()})


def write_outputs(cfg: BranchTestConfig, results: BranchResults, rows: list[dict]) -> str:
    cfg.output_dir.mkdir(parents=True, exist_ok=True)
    table = markdown_table(rows)
    (cfg.output_dir / "branch_test.md").write_text(table)
    with (cfg.output_dir / "branch_test.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    with (cfg.output_dir / "branch_test_branches.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["state_seed", "candidate", "success", "severe_failure", "branch_return", "steps",
                         *(f"score_{name}" for name in results.scores)])
        for i, point in enumerate(results.points):
            for k in range(results.success.shape[1]):
                writer.writerow([point.seed, k, bool(results.success[i, k]), bool(results.severe_failure[i, k]),
                                 float(results.returns[i, k]), int(results.steps[i, k]),
                                 *(float(score[i, k]) for score in results.scores.values())])
    plot(results.success, results.scores, cfg.output_dir / "branch_test.png",
         f"{cfg.task}: {len(results.points)} held-out states × K = {cfg.candidates} branches")
    return table


def main() -> None:
    cfg = draccus.parse(config_class=BranchTestConfig)
    cfg.task = cfg.task.removesuffix("-v0")
    base = load_frozen_base(cfg.base_policy_path, device=cfg.device)
    critics: dict[str, Critic] = {}
    for path in cfg.critic_paths:
        critic = ImagineRLCritic(path, base, cfg.device)
        critics[critic.name if critic.name not in critics else f"{critic.name} ({path})"] = critic
    results = run_branch_test(cfg, base, critics)
    rows = summarize(results.success, results.returns, results.scores)
    print("\n" + write_outputs(cfg, results, rows))
    random_pick, ceiling = rows[0], rows[-1]
    picks = "".join(f", {r['picker']} {100 * r['success_rate']:.0f} % (AUC {r['auc']:.2f})" for r in rows[1:-1])
    print(f"{cfg.task} branch test over {len(results.points)} held-out states × {cfg.candidates} candidates: "
          f"{random_pick['picker']} {100 * random_pick['success_rate']:.0f} %{picks}, "
          f"{ceiling['picker']} {100 * ceiling['success_rate']:.0f} %; tables and figure in {cfg.output_dir}")


if __name__ == "__main__":
    main()
