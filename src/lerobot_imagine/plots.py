"""The figures: both arms' torques over time, world-model error against horizon, decoded visual predictions."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lerobot_imagine.envs import TORQUE_NAMES


def plot_torques(
    series: dict[str, tuple[np.ndarray, str]],
    path: Path,
    title: str,
    events: list[tuple[int, str]] = (),
    fps: int = 30,
) -> None:
    """Write a 7 × 2 figure (left arm, right arm) of the efforts in ``series``.

    ``series`` maps a legend label to a (T, 14) array and a colour; ``events`` marks
    (step, label) moments, such as a button latching, on every panel.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(7, 2, figsize=(10, 11), sharex=True)
    for i, name in enumerate(TORQUE_NAMES):
        ax = axes[i % 7, i // 7]
        for label, (values, color) in series.items():
            ax.plot(np.arange(len(values)) / fps, values[:, i], lw=1.0, color=color, label=label)
        unit = "N" if "gripper" in name else "N·m"
        ax.set_ylabel(f"{name.split('.')[0].split('_', 1)[1]}\n[{unit}]", fontsize=7)
        ax.tick_params(labelsize=7)
        for step, label in events:
            ax.axvline(step / fps, color="tab:green", lw=0.8, ls="--")
            if i % 7 == 0:
                ax.text(step / fps, ax.get_ylim()[1], label, fontsize=6, color="tab:green", va="top")
    axes[0, 0].set_title("L (left arm)", fontsize=9)
    axes[0, 1].set_title("R (right arm)", fontsize=9)
    if len(series) > 1:
        axes[0, 1].legend(fontsize=7, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("time [s]", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_horizon(horizon: dict[str, list[dict[str, float]]], path: Path, title: str) -> None:
    """Write the error-against-horizon figure: visual cosine and torque RMSE at each step
    k = 1..H_f, a line per method; ``horizon`` maps a method to one metrics dict per k (the
    first method, the world model, drawn solid and the baselines dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    panels = (("visual_cos", "visual cosine ↑"), ("torque_rmse", "torque RMSE [N·m, N] ↓"))
    for ax, (key, label) in zip(axes, panels):
        for method, per_step in horizon.items():
            steps = np.arange(1, len(per_step) + 1)
            first = method == next(iter(horizon))  # the world model: solid, the baselines dashed
            ax.plot(steps, [m[key] for m in per_step], marker="o", ms=3, lw=2.0 if first else 1.2,
                    ls="-" if first else "--", label=method)
        ax.set_xlabel("prediction step k", fontsize=8)
        ax.set_ylabel(label, fontsize=8)
        ax.set_xticks(steps)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_visual_predictions(columns: dict[str, np.ndarray], path: Path, title: str, row_labels: list[str]) -> None:
    """Write a grid of frames: a column per entry of ``columns`` (a label and an array
    (windows, cameras, 3, h, w) in [0, 1]), a row per window; each cell shows the cameras
    side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n_rows = len(row_labels)
    n_cameras = next(iter(columns.values())).shape[1]
    fig, axes = plt.subplots(n_rows, len(columns), figsize=(2.2 * n_cameras * len(columns) / 2, 1.3 * n_rows + 0.6),
                             squeeze=False)
    for j, (label, frames) in enumerate(columns.items()):
        for i in range(n_rows):
            ax = axes[i, j]
            ax.imshow(np.concatenate(list(frames[i].transpose(0, 2, 3, 1)), axis=1).clip(0, 1))
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(label, fontsize=8)
            if j == 0:
                ax.set_ylabel(row_labels[i], fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
