"""The paper's tables and figures, made from the phase records of ``lerobot-imagine
reproduce`` (:mod:`.phase_records`), with the paper's numbers beside ours
(:mod:`.paper_numbers`).  Whatever has no record yet shows as "–", so the report can be
made after any phase.

Written to ``results_dir``:

- ``success.md`` / ``.csv``: task × method success over the evaluation trials (RL methods:
  mean ± standard deviation over seeds, and every seed with its Wilson 95 % interval), and
  Imagine-RL's rise over each method beside the paper's;
- ``success_curve.md`` / ``.png``: success against online episodes on the curve task;
- ``world_model.md``: VTLWM and its baselines on every task beside the paper's tables
  (the per-task figures are in ``world_model/<Task>/``);
- ``critic_discrimination.md`` / ``.png``: ΔQ of DSRL and Imagine-RL per task beside the
  paper's, and the box plot of the final-step values;
- ``ablations.md``: Imagine-RL against its ablations;
- ``phases.md``: every finished phase with its wall time, commit and machine.
"""

from __future__ import annotations

import csv
import re
import statistics
from pathlib import Path

import torch

from lerobot_imagine.analysis.critic_discrimination import CRITICS
from lerobot_imagine.analysis.critic_discrimination import plot as plot_critic_discrimination
from lerobot_imagine.confidence_intervals import wilson_interval
from lerobot_imagine.envs import TASKS

from . import paper_numbers as paper
from .methods import ABLATIONS, BASES, LABELS, RL_METHODS

MISSING = "–"
_SEED = re.compile(r"seed(\d+)$")
_ROUND = re.compile(r"round(\d+)$")


def _by_id(records: list[dict]) -> dict[str, dict]:
    return {r["phase"]: r for r in records}


def _rate(result: dict) -> float:
    return result["successes"] / result["episodes"]


def _counts(result: dict) -> str:
    """Successes over trials and their Wilson 95 % interval in %: ``22/50; 31–58``."""
    low, high = wilson_interval(result["successes"], result["episodes"])
    return f"{result['successes']}/{result['episodes']}; {100 * low:.0f}–{100 * high:.0f}"


def _cell(result: dict) -> str:
    return f"{100 * _rate(result):.0f} % ({_counts(result)})"


def _seed_results(records: dict[str, dict], prefix: str) -> list[tuple[int, dict]]:
    """(seed, results) of the records ``<prefix>/seed<k>``, by seed."""
    found = []
    for phase, record in records.items():
        head, _, tail = phase.rpartition("/")
        if head == prefix and (match := _SEED.fullmatch(tail)):
            found.append((int(match.group(1)), record["results"]))
    return sorted(found, key=lambda item: item[0])


def _seeds(count: int) -> str:
    return f"{count} seed{'s' * (count != 1)}"


def _mean_sd(values: list[float]) -> tuple[float, float]:
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else 0.0)


def _method_rate(records: dict[str, dict], task: str, method: str) -> tuple[str, float | None, list]:
    """A success cell, the mean rate (None when nothing is evaluated) and the per-seed rows."""
    if method in BASES:
        record = records.get(f"{task}/eval/{method}")
        if record is None:
            return MISSING, None, []
        return _cell(record["results"]), _rate(record["results"]), [(None, record["results"])]
    seeds = _seed_results(records, f"{task}/eval/{method}")
    if not seeds:
        return MISSING, None, []
    return _over_seeds([r for _, r in seeds]), _mean_sd([_rate(r) for _, r in seeds])[0], seeds


def _mean_spread(rates: list[float]) -> str:
    """``24 ± 6 %`` over several seeds (sample standard deviation), ``24 %`` for one."""
    mean, sd = _mean_sd(rates)
    return f"{100 * mean:.0f}{f' ± {100 * sd:.0f}' if len(rates) > 1 else ''} %"


def _over_seeds(results: list[dict]) -> str:
    """An RL method's success cell: the mean (± spread) over seeds, then every seed's
    successes and Wilson interval."""
    per_seed = ", ".join(f"[{_counts(r)}]" for r in results)
    return f"{_mean_spread([_rate(r) for r in results])} ({_seeds(len(results))}: {per_seed})"


def success_tables(records: dict[str, dict], results_dir: Path) -> list[Path]:
    methods = (*BASES, *RL_METHODS)
    lines = ["| task | " + " | ".join(LABELS[m] for m in methods) + " |", "|---|" + "---|" * len(methods)]
    rows, means = [], {m: {} for m in methods}
    for task in TASKS:
        cells = []
        for method in methods:
            cell, mean, seeds = _method_rate(records, task, method)
            cells.append(cell)
            if mean is not None:
                means[method][task] = mean
            for seed, result in seeds:
                low, high = wilson_interval(result["successes"], result["episodes"])
                rows.append({"task": task, "method": method, "seed": "" if seed is None else seed,
                             "successes": result["successes"], "episodes": result["episodes"],
                             "success_rate": round(_rate(result), 4), "wilson_low": round(low, 4),
                             "wilson_high": round(high, 4), "action_mode": result.get("action_mode", "")})
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    lines += ["", "Cells: success over the evaluation trials (base: Wilson 95 % interval in brackets; RL methods: "
              "mean ± standard deviation over RL seeds, then each seed's successes and Wilson interval). RL policies "
              "act with sampled noise (w ~ π_θ), the bases with w ~ N(0, I); every method of a task on the same "
              "seeds.", "",
              "| Imagine-RL minus | tasks with both | ours (points, mean over tasks) | paper (average rise, %) |",
              "|---|---|---|---|"]
    for method, rise in paper.SUCCESS_RISE_OVER.items():
        tasks = [t for t in means["imagine_rl"] if t in means[method]]
        ours = (f"{100 * statistics.fmean(means['imagine_rl'][t] - means[method][t] for t in tasks):+.1f}"
                if tasks else MISSING)
        lines.append(f"| {LABELS[method]} | {len(tasks)} | {ours} | +{rise} |")
    md, table = results_dir / "success.md", results_dir / "success.csv"
    md.write_text("# Success over the evaluation trials\n\n" + "\n".join(lines) + "\n")
    _write_csv(table, rows, ["task", "method", "seed", "successes", "episodes", "success_rate", "wilson_low",
                             "wilson_high", "action_mode"])
    return [md, table]


def curve(records: dict[str, dict], results_dir: Path, task: str, main_rounds: int,
          episodes_per_round: int) -> list[Path]:
    """Success against online episodes: the curve phases, and the main evaluation at
    ``main_rounds``."""
    points: dict[str, dict[int, list[float]]] = {m: {} for m in RL_METHODS}
    for method in RL_METHODS:
        for seed, result in _seed_results(records, f"{task}/eval/{method}"):
            points[method].setdefault(main_rounds, []).append(_rate(result))
        for phase, record in records.items():
            head, _, tail = phase.rpartition("/")
            if head.startswith(f"{task}/curve/{method}/seed") and (match := _ROUND.fullmatch(tail)):
                points[method].setdefault(int(match.group(1)), []).append(_rate(record["results"]))
    if not any(points.values()):
        return []
    base = records.get(f"{task}/eval/flow_base")
    lines = [f"# {task}: success against online episodes", "",
             "| online episodes | " + " | ".join(LABELS[m] for m in RL_METHODS) + " |", "|---|---|---|"]
    every_round = sorted({r for p in points.values() for r in p})
    for r in every_round:
        cells = []
        for method in RL_METHODS:
            rates = points[method].get(r)
            cells.append(MISSING if not rates else
                         f"{_mean_spread(rates)} ({_seeds(len(rates))})")
        lines.append(f"| {r * episodes_per_round} | " + " | ".join(cells) + " |")
    if base is not None:
        lines += ["", f"The base (w ~ N(0, I)): {_cell(base['results'])}. Online episodes 0 is the actor after the "
                      f"warm-up steps alone. Paper: +{paper.PRESS_BUTTON_RISE_AFTER_100} % after 100 online episodes "
                      f"on PressButton."]
    md = results_dir / "success_curve.md"
    md.write_text("\n".join(lines) + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.6, 3.8))
    for method, colour in zip(RL_METHODS, ("tab:gray", "tab:blue"), strict=True):
        rounds = sorted(points[method])
        if not rounds:
            continue
        x = [r * episodes_per_round for r in rounds]
        mean = [100 * statistics.fmean(points[method][r]) for r in rounds]
        sd = [100 * _mean_sd(points[method][r])[1] for r in rounds]
        ax.plot(x, mean, "o-", color=colour, label=LABELS[method])
        ax.fill_between(x, [m - s for m, s in zip(mean, sd, strict=True)],
                        [m + s for m, s in zip(mean, sd, strict=True)], color=colour, alpha=0.15)
        for r, xi in zip(rounds, x, strict=True):
            ax.scatter([xi] * len(points[method][r]), [100 * v for v in points[method][r]], s=8, color=colour)
    if base is not None:
        ax.axhline(100 * _rate(base["results"]), color="k", ls="--", lw=1, label=LABELS["flow_base"])
    ax.set(xlabel="online episodes (after 50 warm-up episodes)", ylabel="success (%)", ylim=(-2, 102),
           title=f"{task}: success with more online data")
    ax.legend(fontsize=8)
    fig.tight_layout()
    png = results_dir / "success_curve.png"
    fig.savefig(png, dpi=130)
    plt.close(fig)
    return [md, png]


def world_model_table(records: dict[str, dict], results_dir: Path) -> list[Path]:
    lines = ["| task | method | windows | visual cos ↑ | torque MAE ↓ | MSE ↓ | RMSE ↓ | paper: cos, MAE, MSE, RMSE |",
             "|---|---|---|---|---|---|---|---|"]
    found = False
    for task in TASKS:
        record = records.get(f"{task}/world_model")
        if record is None:
            continue
        found = True
        p = paper.TORQUE_ERRORS[task]
        theirs = f"{paper.VISUAL_COSINE[task]:.3f}, {p['mae']:.4f}, {p['mse']:.4f}, {p['rmse']:.4f}"
        for row in record["results"]["world_model_eval"]:
            lines.append(f"| {task} | {row['method']} | {row['windows']} | {float(row['visual_cos']):.3f} | "
                         f"{float(row['torque_mae']):.4f} | {float(row['torque_mse']):.4f} | "
                         f"{float(row['torque_rmse']):.4f} | {theirs if row['method'] == 'VTLWM' else ''} |")
    if not found:
        return []
    lines += ["", "Decoded visual predictions at t + H_f (a pixel decoder trained on the frozen VTLWM's latents of the "
                  "training frames; no critic or policy uses it): pixel MSE against the true frame.", "",
              "| task | windows | decoded VTLWM prediction | decoded true latent (decoder's floor) | repeat O_t | "
              "mean image |", "|---|---|---|---|---|---|"]
    for task in TASKS:
        record = records.get(f"{task}/world_model")
        for row in (record["results"]["visual_predictions"] if record else []):
            lines.append(f"| {task} | {row['windows']} | " + " | ".join(
                f"{float(row[k]):.4f}" for k in ("decoded_prediction", "decoded_truth", "repeat_frame", "mean_image"))
                + " |")
    md = results_dir / "world_model.md"
    md.write_text("# World model: H_f = 10 rollouts on held-out episodes\n\n" + "\n".join(lines) + "\n\nTorque "
                  "errors in N·m (joints) and N (grippers) over the 10 imagined steps; the paper's were measured on "
                  "real PIPER arms. Error against the horizon, torque and decoded visual predictions per task: "
                  "`world_model/<Task>/`.\n")
    return [md]


def critic_discrimination(records: dict[str, dict], results_dir: Path) -> list[Path]:
    lines = ["| task | seeds | ΔQ DSRL | ΔQ Imagine-RL | paper: DSRL, Imagine-RL |", "|---|---|---|---|---|"]
    plotted = []
    for task in TASKS:
        seeds = _seed_results(records, f"{task}/critic_discrimination")
        if not seeds:
            continue
        cells = []
        for name in CRITICS:
            mean, sd = _mean_sd([r["delta_q"][name] for _, r in seeds])
            cells.append(f"{mean:.3f} ± {sd:.3f}")
        p = paper.DELTA_Q[task]
        lines.append(f"| {task} | {len(seeds)} | {cells[0]} | {cells[1]} | {p['dsrl']:.3f}, {p['imagine_rl']:.3f} |")
        first = seeds[0][1]
        plotted.append({"task": task, **first["delta_q"],
                        "final": {name: (torch.tensor(v["values"]), torch.tensor(v["success"]))
                                  for name, v in first["final"].items()}})
    if not plotted:
        return []
    md, png = results_dir / "critic_discrimination.md", results_dir / "critic_discrimination.png"
    md.write_text("# Critic discrimination on held-out trajectories\n\n" + "\n".join(lines) + "\n\nΔQ = E[Q̃ | success] "
                  "− E[Q̃ | failure] of the within-critic standardized values at the final query step, mean ± standard "
                  "deviation over RL seeds; the box plot shows the first seed.\n")
    plot_critic_discrimination(plotted, png)
    return [md, png]


def ablation_table(records: dict[str, dict], results_dir: Path) -> list[Path]:
    """Imagine-RL beside each ablation that has an evaluation, on the tasks that ran one."""
    ablations = [f"imagine_rl-{a}" for a in ABLATIONS
                 if any(_seed_results(records, f"{task}/eval/imagine_rl-{a}") for task in TASKS)]
    if not ablations:
        return []
    methods = ["imagine_rl", *ablations]
    lines = ["| task | " + " | ".join(LABELS[m] for m in methods) + " |", "|---|" + "---|" * len(methods)]
    for task in TASKS:
        ablated = [_seed_results(records, f"{task}/eval/{m}") for m in ablations]
        if not any(ablated):
            continue
        seeds = {s for rows in ablated for s, _ in rows}
        full = [(s, r) for s, r in _seed_results(records, f"{task}/eval/imagine_rl") if s in seeds]
        cells = []
        for rows in (full, *ablated):
            if not rows:
                cells.append(MISSING)
                continue
            cells.append(_over_seeds([r for _, r in rows]))
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    md = results_dir / "ablations.md"
    md.write_text("# Imagine-RL against its ablations\n\n" + "\n".join(lines) + "\n\nSuccess over the evaluation "
                  "trials (sampled noise), mean over the RL seeds the ablations ran, then each seed with its Wilson 95 % "
                  "interval; the full method's column keeps only those seeds.\n")
    return [md]


def phase_table(records: list[dict], results_dir: Path) -> list[Path]:
    lines = ["| phase | wall time (min) | finished | commit | machine |", "|---|---|---|---|---|"]
    total = 0.0
    for r in sorted(records, key=lambda r: r["finished"]):
        total += r["wall_min"]
        commit = r["commit"]["id"][:9] + (" (modified)" if r["commit"].get("dirty") else "")
        m = r["machine"]
        where = f"{m['cpu']}, {m['cores']} cores" + (f", {m['gpu']}" if m.get("gpu") else "") + \
            f", load {m['load_1min']}"
        calls = f" ({r['calls']} calls)" if r.get("calls", 1) > 1 else ""
        lines.append(f"| {r['phase']} | {r['wall_min']:.1f}{calls} | {r['finished']} | {commit} | {where} |")
    md = results_dir / "phases.md"
    md.write_text(f"# Finished phases: {len(records)}, {total / 60:.1f} h in all\n\n" + "\n".join(lines) + "\n")
    return [md]


def _write_csv(path: Path, rows: list[dict], fields: list[str]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)


def write_report(results_dir: Path, records: list[dict], curve_task: str | None = None, main_rounds: int = 5,
                 episodes_per_round: int = 10) -> list[Path]:
    """Every table and figure the records allow; the paths written."""
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    by_id = _by_id(records)
    written = success_tables(by_id, results_dir)
    if curve_task is not None:
        written += curve(by_id, results_dir, curve_task, main_rounds, episodes_per_round)
    written += world_model_table(by_id, results_dir)
    written += critic_discrimination(by_id, results_dir)
    written += ablation_table(by_id, results_dir)
    written += phase_table(records, results_dir)
    return written
