"""The torque figure: both arms' 14 efforts over time, one panel per joint."""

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
