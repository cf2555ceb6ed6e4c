"""The paper's world-model analysis on held-out episodes, as tables and figures (the command
line is ``lerobot-imagine eval-world-model``, :mod:`lerobot_imagine.commands.eval_world_model`).

What is compared, and against which baselines, is documented in
:mod:`lerobot_imagine.world_model.evaluation`, the library this command runs, and the decoder of
the visual predictions in :mod:`lerobot_imagine.world_model.pixel_decoder`.  It writes to
``--output_dir``: ``world_model_eval.md`` and ``.csv`` (every method over all H_f steps),
``world_model_horizon.csv`` and ``world_model_horizon_<task>.png`` (the errors at each step
k), ``torque_<task>.png`` (both arms' measured and predicted torque), and, unless
``--decoder_steps=0``, ``visual_predictions.md`` and ``.csv`` and
``visual_predictions_<task>.png`` (decoded predicted frames at t + H_f).

    lerobot-imagine eval-world-model --world_model_path=outputs/vtlwm/checkpoints/last/pretrained_model \\
        --heldout=[data/heldout/PressButton] --train=[data/demos/PressButton]
"""

from __future__ import annotations

import csv
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lerobot_imagine.frozen_bases import resolve_pretrained_path
from lerobot_imagine.plots import plot_horizon, plot_torques, plot_visual_predictions
from lerobot_imagine.policies.vtlwm import VTLWMPolicy

from .evaluation import METHODS, Evaluation, evaluate, load_dataset, task_name
from .pixel_decoder import (
    VISUAL_COMPARISONS,
    decode,
    train_pixel_decoder,
    visual_prediction_scores,
)


@dataclass
class WorldModelEvalConfig:
    world_model_path: Path = Path("outputs/vtlwm/checkpoints/last/pretrained_model")
    #: Held-out dataset roots, one per task.
    heldout: list[str] = field(default_factory=list)
    #: Training dataset roots (same order): the training-set mean, the linear one-step
    #: predictor and the pixel decoder are fit on them (on the held-out episodes
    #: themselves for a task without one, which the tables then say).
    train: list[str] = field(default_factory=list)
    output_dir: Path = Path("outputs/world_model_eval")
    #: Frames between consecutive evaluation windows.
    stride: int = 3
    batch_size: int = 64
    #: Ridge strength of the linear one-step baseline x_{t+1} ≈ W [x_t, a_t, 1], on
    #: standardized features; unset, the one of RIDGE_GRID (1e-6 .. 10) that best predicts
    #: every fifth training episode from the others.
    linear_ridge: float | None = None
    #: Adam steps of the pixel decoder z → frames (trained on the training frames' latents,
    #: for the visual-prediction figure and table only); 0 skips the visual predictions.
    decoder_steps: int = 300
    #: Held-out windows shown in visual_predictions_<task>.png, evenly spaced over all windows.
    visual_windows: int = 4
    #: Seed of the pixel decoder's initial weights and minibatches.
    seed: int = 0


def write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def visual_predictions(cfg: WorldModelEvalConfig, policy: VTLWMPolicy, evaluation: Evaluation, name: str) -> dict:
    """Train the pixel decoder on the training latents, draw the task's figure and return
    its table row (pixel MSE at t + H_f of each comparison, and the decoder's cost)."""
    d_z, f = policy.config.embed_dim, policy.config.horizon
    train, heldout = evaluation.train_latents, evaluation.heldout_latents
    start = time.perf_counter()
    decoder, losses = train_pixel_decoder(train["x"][:, :d_z], train["images"], cfg.decoder_steps, cfg.seed)
    seconds = time.perf_counter() - start
    rows, future = evaluation.rows, evaluation.rows + f
    predicted_z, true_z = evaluation.final_predictions[:, :d_z], heldout["x"][future, :d_z]
    scores = visual_prediction_scores(decoder, predicted_z, true_z, heldout["images"][rows], heldout["images"][future])
    shown = np.unique(np.linspace(0, len(rows) - 1, cfg.visual_windows).round().astype(int))
    plot_visual_predictions(
        {"$O^{GT}_t$": heldout["images"][rows[shown]].float().numpy() / 255,
         f"$O^{{GT}}_{{t+{f}}}$": heldout["images"][future[shown]].float().numpy() / 255,
         f"VTLWM $O^P_{{t+{f}}}$ (decoded)": decode(decoder, predicted_z[shown]).numpy(),
         f"true $z_{{t+{f}}}$ (decoded)": decode(decoder, true_z[shown]).numpy()},
        cfg.output_dir / f"visual_predictions_{name}.png",
        f"{name}: VTLWM's {f}-step visual predictions through a pixel decoder (analysis only)",
        [f"ep {heldout['episode_index'][t].item()}, t={heldout['frame_index'][t].item()}" for t in rows[shown]],
    )
    return {"task": name, "windows": len(rows), **scores, "decoder_train_mse": float(np.mean(losses[-20:])),
            "decoder_seconds": seconds}


def analyse_world_model(cfg: WorldModelEvalConfig) -> str:
    """Evaluate the world model on every held-out dataset and write the tables and figures to
    ``output_dir``; the closing one-line summary.  Refuses (``ValueError``) options that name
    no held-out data or no decoder steps that make sense."""
    if not cfg.heldout:
        raise ValueError("Give --heldout=[<dataset root>,...] (one held-out dataset per task).")
    if cfg.decoder_steps < 0 or cfg.visual_windows < 1:
        raise ValueError(f"--decoder_steps must be >= 0 and --visual_windows >= 1, got {cfg.decoder_steps} and "
                         f"{cfg.visual_windows}.")
    policy = VTLWMPolicy.from_pretrained(resolve_pretrained_path(cfg.world_model_path)).eval()
    h, f = policy.config.history, policy.config.horizon
    cfg.output_dir.mkdir(parents=True, exist_ok=True)
    rows, horizon_rows, visual_rows, untrained, ridges = [], [], [], [], {}
    for i, root in enumerate(cfg.heldout):
        heldout = load_dataset(root)
        train = load_dataset(cfg.train[i]) if i < len(cfg.train) else None
        name = task_name(heldout)
        if train is None:
            untrained.append(name)
        evaluation = evaluate(policy, heldout, train, cfg.stride, cfg.batch_size, cfg.linear_ridge,
                              keep_images=cfg.decoder_steps > 0)
        measured, predicted = evaluation.torque_trace
        ridges[name] = evaluation.linear_ridge
        plot_torques(
            {"measured": (measured, "tab:red"), f"VTLWM ({f}-step rollouts)": (predicted, "tab:blue")},
            cfg.output_dir / f"torque_{name}.png", f"{name}: torque, measured vs VTLWM, held-out episode 0",
        )
        plot_horizon(evaluation.horizon, cfg.output_dir / f"world_model_horizon_{name}.png",
                     f"{name}: error against prediction step, {evaluation.windows} held-out windows")
        for method in METHODS:
            rows.append({"task": name, "method": method, "windows": evaluation.windows, **evaluation.results[method]})
            horizon_rows += [{"task": name, "method": method, "k": k + 1, **metrics}
                             for k, metrics in enumerate(evaluation.horizon[method])]
        if cfg.decoder_steps > 0:
            visual_rows.append(visual_predictions(cfg, policy, evaluation, name))
    write_csv(cfg.output_dir / "world_model_eval.csv", rows)
    write_csv(cfg.output_dir / "world_model_horizon.csv", horizon_rows)
    note = (f"No --train dataset for {', '.join(untrained)}: its baselines (and decoder) were fit on the "
            "held-out episodes themselves.\n\n" if untrained else "")
    lines = [
        "| task | method | windows | visual cos ↑ | torque MAE ↓ | torque MSE ↓ | torque RMSE ↓ | MAE (τ̂) | RMSE (τ̂) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['task']} | {r['method']} | {r['windows']} | {r['visual_cos']:.3f} | {r['torque_mae']:.4f} | "
            f"{r['torque_mse']:.4f} | {r['torque_rmse']:.4f} | {r['torque_mae_normalized']:.3f} | "
            f"{r['torque_rmse_normalized']:.3f} |"
        )
    horizon_lines = ["| task | method | " + " | ".join(f"k={k}" for k in range(1, f + 1)) + " |",
                     "|---|---|" + "---|" * f]
    for name in dict.fromkeys(r["task"] for r in rows):
        for method in METHODS:
            per_step = [r for r in horizon_rows if r["task"] == name and r["method"] == method]
            horizon_lines.append(f"| {name} | {method} | " + " | ".join(
                f"{r['visual_cos']:.3f} / {r['torque_rmse']:.3f}" for r in per_step) + " |")
    table = "\n".join(lines)
    (cfg.output_dir / "world_model_eval.md").write_text(
        f"# World-model evaluation, H = {h}, H_f = {f}\n\n{note}"
        f"Torque errors in N·m (joints) and N (grippers), and in normalized units τ̂. The linear one-step "
        f"predictor is x_(t+1) = W [x_t, a_t, 1] fit on the training frames (ridge "
        f"{', '.join(f'{k} {v:g}' for k, v in ridges.items())}), rolled out like VTLWM.\n\n{table}\n\n"
        f"## Against the prediction step k: visual cos ↑ / torque RMSE ↓ (N·m, N)\n\n" + "\n".join(horizon_lines) + "\n"
    )
    print(table)
    written = "world_model_eval.md/.csv, world_model_horizon.csv, torque and horizon figures"
    if visual_rows:
        write_csv(cfg.output_dir / "visual_predictions.csv", visual_rows)
        visual_lines = ["| task | windows | " + " | ".join(VISUAL_COMPARISONS.values())
                        + " | decoder train MSE | decoder s |",
                        "|---|---|" + "---|" * (len(VISUAL_COMPARISONS) + 2)]
        for r in visual_rows:
            visual_lines.append(f"| {r['task']} | {r['windows']} | " + " | ".join(
                f"{r[c]:.5f}" for c in VISUAL_COMPARISONS) + f" | {r['decoder_train_mse']:.5f} | "
                f"{r['decoder_seconds']:.1f} |")
        (cfg.output_dir / "visual_predictions.md").write_text(
            f"# Visual predictions at t + H_f = t + {f}, decoded to pixels\n\n{note}"
            f"Pixel MSE (frames in [0, 1], all cameras) against the real frame O^GT_(t+{f}) over every held-out "
            f"window. The decoder (z → frames, {cfg.decoder_steps} Adam steps on the training frames, seed "
            f"{cfg.seed}) is for this analysis only; the decoded true latent is its own ceiling.\n\n"
            + "\n".join(visual_lines) + "\n"
        )
        written += ", visual_predictions.md/.csv and figures"
    return f"wrote {written} for {len(rows) // len(METHODS)} task(s) to {cfg.output_dir}"
