"""How much can noise alone change a frozen base's outcome? (the command line is
``lerobot-imagine steerability``, :mod:`lerobot_imagine.commands.steerability`)

From N fixed start states (the sim reset to seeds ``seed`` .. ``seed + N − 1``; it is
deterministic) the base runs K episodes per state and noise source, with fresh noise at
every VLA query.  Per noise source it reports

- the success rate over the N · K episodes, with a Wilson 95 % interval;
- the fraction of start states that at least one of the K episodes solves: the ceiling of
  noise-space RL, whose actor picks noise per state;
- how per-state success spreads: the number of states by successes out of K.

Noise sources (``--noises``), ε per query:

    normal     ε ~ N(0, I) over the whole chunk (the base alone)
    scaled:S   S · N(0, I)
    tanh:B     B · tanh(N(0, I)) (a tanh-bounded actor's range)
    knots:M    M knots ~ N(0, I) interpolated over the chunk (unit variance per step)
    zero       ε = 0; deterministic, so one episode per state stands for all K

Episode k of every state draws from a generator seeded by (state seed, k), the same for
every source: sources differ only in how they shape the same draws.

    lerobot-imagine steerability --base_policy_path=outputs/base/PressButton --task=PressButton \\
        --states=20 --noises_per_state=8 --seed=1000 --output_dir=outputs/steerability/PressButton

Writes ``steerability.md`` / ``.csv`` (one row per source), ``steerability_episodes.csv``
(one row per episode) and ``steerability.png`` (per-state success per source) to
``output_dir``.
"""

from __future__ import annotations

import csv
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch import Tensor
from tqdm import tqdm

from lerobot_imagine.confidence_intervals import wilson_interval
from lerobot_imagine.frozen_bases import NoiseParameterization, make_noise_parameterization
from lerobot_imagine.rl.collect import ChooseLatent, collect_episode, make_sim

NOISE_KINDS = ("normal", "scaled", "tanh", "knots", "zero")


@dataclass(frozen=True)
class NoiseSource:
    """One way of drawing the base's noise at each query (see the module docstring)."""

    kind: str
    value: float | None = None

    @classmethod
    def parse(cls, spec: str) -> NoiseSource:
        kind, _, value = spec.partition(":")
        if kind not in NOISE_KINDS:
            raise ValueError(f"Unknown noise source {spec!r}; expected one of normal, scaled:S, tanh:B, knots:M, zero.")
        needs_value = kind in ("scaled", "tanh", "knots")
        if needs_value != bool(value):
            form = f"{kind}:<number>" if needs_value else kind
            raise ValueError(f"Noise source {spec!r} must be written {form}.")
        if not needs_value:
            return cls(kind)
        try:
            number = float(value)
        except ValueError:
            raise ValueError(f"Noise source {spec!r}: {value!r} is not a number.") from None
        if number <= 0 or (kind == "knots" and not number.is_integer()):
            wanted = "a whole number of knots >= 2" if kind == "knots" else "a positive number"
            raise ValueError(f"Noise source {spec!r}: expected {wanted} after the colon.")
        return cls(kind, number)

    @property
    def spec(self) -> str:
        if self.value is None:
            return self.kind
        return f"{self.kind}:{int(self.value) if self.kind == 'knots' else self.value:g}"

    @property
    def label(self) -> str:
        if self.value is None:
            return {"normal": "N(0, I)", "zero": "zero noise"}[self.kind]
        return {"scaled": f"{self.value:g}·N(0, I)", "tanh": f"{self.value:g}·tanh(N(0, I))",
                "knots": f"{self.value:g} knots"}[self.kind]

    @property
    def deterministic(self) -> bool:
        return self.kind == "zero"

    def parameterization(self, horizon: int, action_dim: int) -> NoiseParameterization:
        if self.kind == "knots":
            return make_noise_parameterization("knots", horizon, action_dim, knots=int(self.value))
        return make_noise_parameterization("full_chunk", horizon, action_dim)

    def sample(self, shape: tuple[int, ...], generator: torch.Generator) -> Tensor:
        """Latents of ``shape`` for :meth:`parameterization`."""
        draw = torch.randn(shape, generator=generator)
        if self.kind == "scaled":
            return self.value * draw
        if self.kind == "tanh":
            return self.value * torch.tanh(draw)
        if self.kind == "zero":
            return torch.zeros(shape)
        return draw


def noise_generator(state_seed: int, draw: int) -> torch.Generator:
    """The generator of noise draw ``draw`` from the start state ``state_seed``."""
    return torch.Generator().manual_seed(state_seed * 10_000 + draw)


def latent_source(source: NoiseSource, noise_param: NoiseParameterization,
                  generator: torch.Generator) -> ChooseLatent:
    """``choose_latent`` for ``collect_episode``: a fresh draw of ``source`` from ``generator``
    at every query."""
    return lambda batch, draws: source.sample((1, *noise_param.latent_shape), generator)


@dataclass
class SteerabilityConfig:
    #: The frozen base: a ``flow_base`` (or pi0, ...) run folder, checkpoint or hub id.
    base_policy_path: str = "outputs/base/PressButton"
    task: str = "PressButton"
    #: N start states: seeds ``seed`` .. ``seed + states − 1``.
    states: int = 20
    seed: int = 1000
    #: K noise sequences per start state and source.
    noises_per_state: int = 8
    noises: list[str] = field(default_factory=lambda: ["normal", "scaled:0.5", "scaled:1.5", "tanh:1.5",
                                                       "knots:4", "zero"])
    image_size: int = 64
    #: Control steps per episode (default: the task's time-out).
    episode_length: int | None = None
    output_dir: Path = Path("outputs/steerability")
    device: str = "cpu"

    def __post_init__(self):
        if self.states < 1 or self.noises_per_state < 1:
            raise ValueError(f"states and noises_per_state must be >= 1; got {self.states} and {self.noises_per_state}.")
        if not self.noises:
            raise ValueError("noises is empty; give at least one noise source, e.g. --noises=[normal].")
        self.sources  # noqa: B018  (refuse a malformed source before any episode runs)

    @property
    def sources(self) -> list[NoiseSource]:
        return [NoiseSource.parse(spec) for spec in self.noises]


@dataclass
class EpisodeOutcome:
    noise: str
    state_seed: int
    draw: int
    success: bool
    severe_failure: bool
    episode_return: float
    steps: int
    #: The task's progress numbers (``Task.progress``), each at its maximum over the episode.
    progress: dict[str, float] = field(default_factory=dict)

    def as_row(self) -> dict:
        """One CSV row: the fields, and each progress number as ``max_<name>``."""
        row = {k: v for k, v in asdict(self).items() if k != "progress"}
        return {**row, **{f"max_{key}": value for key, value in self.progress.items()}}


def run_episodes(cfg: SteerabilityConfig, base) -> list[EpisodeOutcome]:
    """K episodes per start state and noise source (one for a deterministic source)."""
    env = make_sim(cfg.task, cfg.image_size, cfg.episode_length)
    runs = [(source, seed, draw) for source in cfg.sources for seed in range(cfg.seed, cfg.seed + cfg.states)
            for draw in range(1 if source.deterministic else cfg.noises_per_state)]
    outcomes = []
    bar = tqdm(runs, desc=f"{cfg.task} steerability", unit="episode")
    for source, seed, draw in bar:
        noise_param = source.parameterization(*base.noise_shape)
        choose_latent = latent_source(source, noise_param, noise_generator(seed, draw))
        episode = collect_episode(env, base, noise_param, choose_latent, seed, base.n_action_steps)
        outcomes.append(EpisodeOutcome(source.spec, seed, draw, episode.success, episode.severe_failure,
                                       episode.episode_return, len(episode.frames), episode.progress))
        done = [o for o in outcomes if o.noise == source.spec]
        bar.set_postfix(noise=source.spec, success=f"{sum(o.success for o in done)}/{len(done)}")
    env.close()
    return outcomes


def summarize(outcomes: list[EpisodeOutcome], sources: list[NoiseSource], noises_per_state: int) -> list[dict]:
    """One row per source: success and its interval, the states some noise solves, and the
    histogram of per-state successes out of K (a deterministic source's state counts 0 or K)."""
    rows = []
    for source in sources:
        mine = [o for o in outcomes if o.noise == source.spec]
        per_state: dict[int, list[bool]] = {}
        for o in mine:
            per_state.setdefault(o.state_seed, []).append(o.success)
        successes = sum(o.success for o in mine)
        low, high = wilson_interval(successes, len(mine))
        histogram = [0] * (noises_per_state + 1)
        for results in per_state.values():
            histogram[round(noises_per_state * sum(results) / len(results))] += 1
        states = len(per_state)
        rows.append({
            "noise": source.spec, "label": source.label, "episodes": len(mine), "successes": successes,
            "success_rate": successes / len(mine), "ci_low": low, "ci_high": high, "states": states,
            "states_solved": sum(any(r) for r in per_state.values()) / states,
            "states_always_solved": sum(all(r) for r in per_state.values()) / states,
            "severe_failures": sum(o.severe_failure for o in mine),
            "mean_return": sum(o.episode_return for o in mine) / len(mine), "histogram": histogram,
            **{f"mean_max_{key}": sum(o.progress[key] for o in mine) / len(mine) for key in mine[0].progress},
        })
    return rows


def progress_table(rows: list[dict]) -> str:
    """Where the episodes stopped: per source, the mean over its episodes of each progress
    number's maximum (a 0/1 flag's mean is the share of episodes that reached it); empty when
    the task reports no progress."""
    keys = [key.removeprefix("mean_max_") for key in rows[0] if key.startswith("mean_max_")]
    if not keys:
        return ""
    lines = ["| noise | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
    lines += ["| " + r["label"] + " | " + " | ".join(f"{r['mean_max_' + key]:.2f}" for key in keys) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def markdown_table(rows: list[dict], noises_per_state: int) -> str:
    lines = [f"| noise | success | 95 % interval | successes / episodes | states solved by ≥ 1 of K | "
             f"states solved by all K | states by successes out of K = 0, 1, …, {noises_per_state} | mean return |",
             "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['label']} | {100 * r['success_rate']:.0f} % | {100 * r['ci_low']:.0f}–{100 * r['ci_high']:.0f} % "
              f"| {r['successes']} / {r['episodes']} | {100 * r['states_solved']:.0f} % | "
              f"{100 * r['states_always_solved']:.0f} % | {' '.join(map(str, r['histogram']))} | "
              f"{r['mean_return']:.1f} |" for r in rows]
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(rows), figsize=(2.6 * len(rows), 2.8), sharey=True, squeeze=False)
    for ax, row in zip(axes[0], rows, strict=True):
        ax.bar(range(len(row["histogram"])), row["histogram"], color="tab:blue", alpha=0.7)
        ax.set_xticks(range(len(row["histogram"])))
        ax.set_xlabel("successes out of K", fontsize=8)
        ax.set_title(f"{row['label']}\n{100 * row['success_rate']:.0f} % success, "
                     f"{100 * row['states_solved']:.0f} % solvable", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0, 0].set_ylabel("start states", fontsize=8)
    axes[0, 0].yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def write_outputs(cfg: SteerabilityConfig, outcomes: list[EpisodeOutcome], rows: list[dict]) -> str:
    cfg.output_dir.mkdir(parents=True, exist_ok=True)
    table = markdown_table(rows, cfg.noises_per_state)
    stopped = progress_table(rows)
    if stopped:
        table += ("\nWhere the episodes stopped: the mean over episodes of each progress number's maximum "
                  "(for a 0/1 flag, the share of episodes that reached it).\n\n" + stopped)
    (cfg.output_dir / "steerability.md").write_text(table)
    with (cfg.output_dir / "steerability.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows({**r, "histogram": " ".join(map(str, r["histogram"]))} for r in rows)
    with (cfg.output_dir / "steerability_episodes.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(outcomes[0].as_row()))
        writer.writeheader()
        writer.writerows(o.as_row() for o in outcomes)
    plot(rows, cfg.output_dir / "steerability.png",
         f"{cfg.task}: per-state success over K = {cfg.noises_per_state} noises, {cfg.states} start states")
    return table
