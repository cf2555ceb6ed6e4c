"""``lerobot-imagine eval-world-model``: the paper's world-model analysis on held-out episodes.

What is compared, and against which baselines, is documented in
:mod:`lerobot_imagine.world_model_eval`, the library this command runs; it writes
``world_model_eval.md`` and ``.csv`` and ``torque_<task>.png`` to ``--output_dir``.

    lerobot-imagine eval-world-model --world_model_path=outputs/vtlwm/checkpoints/last/pretrained_model \\
        --heldout=[data/heldout/PressButton] --train=[data/demos/PressButton]
"""

from __future__ import annotations

import csv
import logging
from dataclasses import dataclass, field
from pathlib import Path

import draccus

from lerobot_imagine.base_policies import resolve_pretrained_path
from lerobot_imagine.plots import plot_torques
from lerobot_imagine.policies.vtlwm import VTLWMPolicy
from lerobot_imagine.world_model_eval import METHODS, evaluate, load_dataset, task_name


@dataclass
class WorldModelEvalConfig:
    world_model_path: Path = Path("outputs/vtlwm/checkpoints/last/pretrained_model")
    #: Held-out dataset roots, one per task.
    heldout: list[str] = field(default_factory=list)
    #: Training dataset roots (same order), for the training-set-mean baseline.
    train: list[str] = field(default_factory=list)
    output_dir: Path = Path("outputs/world_model_eval")
    #: Frames between consecutive evaluation windows.
    stride: int = 3
    batch_size: int = 64


def main() -> None:
    logging.basicConfig(level=logging.WARNING)
    cfg = draccus.parse(config_class=WorldModelEvalConfig)
    if not cfg.heldout:
        raise SystemExit("Give --heldout=[<dataset root>,...] (one held-out dataset per task).")
    policy = VTLWMPolicy.from_pretrained(resolve_pretrained_path(cfg.world_model_path)).eval()
    cfg.output_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, root in enumerate(cfg.heldout):
        heldout = load_dataset(root)
        train = load_dataset(cfg.train[i]) if i < len(cfg.train) else None
        name = task_name(heldout)
        results, n_windows, (measured, predicted) = evaluate(policy, heldout, train, cfg.stride, cfg.batch_size)
        plot_torques(
            {"measured": (measured, "tab:red"), "VTLWM (10-step rollouts)": (predicted, "tab:blue")},
            cfg.output_dir / f"torque_{name}.png", f"{name}: torque, measured vs VTLWM, held-out episode 0",
        )
        for method in METHODS:
            rows.append({"task": name, "method": method, "windows": n_windows, **results[method]})
    with open(cfg.output_dir / "world_model_eval.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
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
    table = "\n".join(lines)
    (cfg.output_dir / "world_model_eval.md").write_text(
        f"# World-model evaluation, H = {policy.config.history}, H_f = {policy.config.horizon}\n\n"
        f"Torque errors in N·m (joints) and N (grippers), and in normalized units τ̂.\n\n{table}\n"
    )
    print(table)
    print(f"wrote world_model_eval.md, world_model_eval.csv and torque figures to {cfg.output_dir}")


if __name__ == "__main__":
    main()
