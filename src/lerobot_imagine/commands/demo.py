"""``lerobot-imagine demo``: the scripted expert solving one task in the PIPER sim.

Writes, under ``--output_dir``: ``contact_sheet.png`` (the three cameras over the
episode), ``torque.png`` (the 14 efforts of both arms over time, with the moments the
task's contact events happen) and ``cameras.mp4`` (the three cameras side by side).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lerobot_imagine.config_parsing import parse_or_exit
from lerobot_imagine.envs import CAMERAS, PiperEnv
from lerobot_imagine.plots import plot_torques


@dataclass
class DemoConfig:
    #: SocketPlugIn, PressButton, USBPlugIn or PegInHole (a -v0 suffix is fine).
    task: str = "PressButton"
    seed: int = 0
    #: The expert's noise knob: 0 is the clean expert; about 1 makes it fail often.
    noise: float = 0.0
    output_dir: Path = Path("outputs/demo")
    #: Columns of the contact sheet.
    frames: int = 8
    image_size: int = 128


def write_contact_sheet(frames: list[dict[str, np.ndarray]], steps: list[int], path: Path, columns: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    picks = np.linspace(0, len(frames) - 1, min(columns, len(frames))).round().astype(int)
    fig, axes = plt.subplots(len(CAMERAS), len(picks), figsize=(1.6 * len(picks), 1.7 * len(CAMERAS)), squeeze=False)
    for col, index in enumerate(picks):
        for row, cam in enumerate(CAMERAS):
            ax = axes[row, col]
            ax.imshow(frames[index][cam])
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(f"step {steps[index]}", fontsize=8)
            if col == 0:
                ax.set_ylabel(cam, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_video(frames: list[dict[str, np.ndarray]], path: Path, fps: int) -> None:
    import cv2

    first = np.concatenate([frames[0][cam] for cam in CAMERAS], axis=1)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (first.shape[1], first.shape[0]))
    for frame in frames:
        writer.write(cv2.cvtColor(np.concatenate([frame[cam] for cam in CAMERAS], axis=1), cv2.COLOR_RGB2BGR))
    writer.release()


def run_demo(cfg: DemoConfig) -> dict:
    env = PiperEnv(cfg.task, observation_height=cfg.image_size, observation_width=cfg.image_size)
    obs, info = env.reset(seed=cfg.seed)
    expert = env.make_expert(expert_noise=cfg.noise, seed=cfg.seed)
    frames, steps, torque, events = [obs["pixels"]], [0], [obs["torque"]], []
    latched = dict(getattr(env.task, "latched", {}))
    for step in tqdm(range(1, env.task.max_episode_steps + 1), desc=f"{env.task.name} expert", leave=False):
        obs, reward, terminated, truncated, info = env.step(expert())
        frames.append(obs["pixels"])
        steps.append(step)
        torque.append(obs["torque"])
        for side, now in getattr(env.task, "latched", {}).items():
            if now and not latched[side]:
                events.append((step, f"{side} latched"))
            latched[side] = now
        if terminated:
            events.append((step, "success" if info["is_success"] else info["failure"]))
            break
    env.close()

    cfg.output_dir.mkdir(parents=True, exist_ok=True)
    write_contact_sheet(frames, steps, cfg.output_dir / "contact_sheet.png", cfg.frames)
    outcome = "success" if info["is_success"] else (info["failure"] or "timed out")
    plot_torques(
        {"measured": (np.asarray(torque), "tab:red")}, cfg.output_dir / "torque.png",
        f"{env.task.name}, seed {cfg.seed}: {outcome}", events=events,
    )
    write_video(frames, cfg.output_dir / "cameras.mp4", PiperEnv.metadata["render_fps"])
    return {"task": env.task.name, "steps": steps[-1], "outcome": outcome, "output_dir": str(cfg.output_dir)}


def main() -> None:
    logging.basicConfig(level=logging.WARNING)
    result = run_demo(parse_or_exit(DemoConfig))
    print(
        f"{result['task']}: {result['outcome']} after {result['steps']} steps; wrote contact_sheet.png, "
        f"torque.png and cameras.mp4 to {result['output_dir']}"
    )

