"""Training the CPU default base policy, one per task, to be frozen under RL (the command
line is ``lerobot-imagine train-base``, :mod:`lerobot_imagine.commands.train_base`).

For every task: ``lerobot-train`` of a ``flow_base`` policy on the task's demonstrations
(the folders ``lerobot-imagine record-demos`` writes), then ``lerobot-eval`` of the
trained policy in the simulator; ends with a success table (Markdown and CSV).

    lerobot-imagine record-demos --episodes=100 --root=data/demos --image_height=64 --image_width=64 --video=false
    lerobot-imagine train-base --demos=data/demos --output_dir=outputs/base

The trained policies are ordinary LeRobot checkpoints
(``<output_dir>/<Task>/checkpoints/last/pretrained_model``): give one to
``--policy.base_policy_path`` or to ``lerobot-eval --policy.path``.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.utils.constants import OBS_IMAGES

from lerobot_imagine.configs import find_preset
from lerobot_imagine.envs import TASKS
from lerobot_imagine.lerobot_runs import BIN, checkpoint, lerobot_eval, set_aside, train_to, trained_steps


@dataclass
class TrainBaseConfig:
    #: Tasks to train and evaluate (default: all four).
    tasks: list[str] = field(default_factory=lambda: list(TASKS))
    #: Folder of demonstrations, one LeRobotDataset per task (``<demos>/<Task>``).
    demos: Path = Path("data/demos")
    repo_prefix: str = "local/piper"
    output_dir: Path = Path("outputs/base")
    #: The ``lerobot-train`` preset (policy size, steps, batch size);
    #: ``configs/flow_base/cpu_torque_aware.json`` trains the TA-VLA-style torque-aware base.
    preset: Path = Path("configs/flow_base/cpu.json")
    #: Override the preset's number of training steps.
    steps: int | None = None
    #: ``lerobot-eval`` episodes per task (0: train only), and how many run side by side.
    eval_episodes: int = 50
    eval_batch_size: int = 10
    #: Cap evaluation episodes at this many control steps (default: each task's own time-out).
    eval_episode_length: int | None = None
    device: str = "cpu"
    #: true: a finished run in ``<output_dir>/<Task>`` is kept (only evaluated), a killed one
    #: continues from its last checkpoint; false: an existing run is moved to
    #: ``<Task>.previous[N]`` (never deleted) and the base is trained afresh.
    resume: bool = True


def demonstration_image_size(dataset: Path) -> int:
    """The side of the demonstrations' square camera images: the base is trained at the size
    it will see, whatever its preset says."""
    features = json.loads((dataset / "meta" / "info.json").read_text())["features"]
    shapes = {key: tuple(f["shape"][:2]) for key, f in features.items() if key.startswith(f"{OBS_IMAGES}.")}
    sizes = set(shapes.values())
    if len(sizes) != 1 or (size := sizes.pop())[0] != size[1]:
        raise ValueError(f"The demonstrations at {dataset} have camera images of {shapes} (height, width); flow_base "
                         f"needs one square size for every camera (record them with --image_height equal to "
                         f"--image_width).")
    return size[0]


def steps_wanted(cfg: TrainBaseConfig) -> int:
    """The optimizer steps a base trains for: ``--steps``, else the preset's."""
    return cfg.steps if cfg.steps is not None else json.loads(cfg.preset.read_text())["steps"]


def train(cfg: TrainBaseConfig, task: str, dataset: Path, run_dir: Path) -> None:
    """``lerobot-train`` of the base until ``run_dir`` has :func:`steps_wanted` steps: a run
    killed after a checkpoint continues from it (``--resume``); one killed before its first
    checkpoint is moved aside (never deleted) and started again."""
    if not (dataset / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"No demonstrations for {task} at {dataset}; record them with "
                                f"`lerobot-imagine record-demos --tasks=[{task}] --root={dataset.parent}`.")
    fresh = [str(BIN / "lerobot-train"), f"--config_path={cfg.preset}",
             f"--dataset.repo_id={cfg.repo_prefix}_{task.lower()}", f"--policy.device={cfg.device}",
             f"--policy.image_size={demonstration_image_size(dataset)}", f"--job_name=flow_base_{task}"]
    train_to(run_dir, steps_wanted(cfg), fresh, [f"--dataset.root={dataset}"], run_dir.parent / f"{task}.train.log")


def evaluate(cfg: TrainBaseConfig, task: str, policy: Path, image_size: int) -> dict:
    return lerobot_eval(policy, task, image_size, cfg.eval_episodes, cfg.output_dir / "eval" / task,
                        cfg.output_dir / f"{task}.eval.log", cfg.eval_batch_size, cfg.device, cfg.eval_episode_length)


def train_bases(cfg: TrainBaseConfig) -> str:
    """Train (or continue, or keep) and evaluate the base of every task; the success table
    as Markdown and CSV in ``output_dir``, and the closing one-line summary."""
    cfg.preset = find_preset(cfg.preset)
    rows = []
    for task in (t.removesuffix("-v0") for t in cfg.tasks):
        run_dir = cfg.output_dir / task
        start = time.perf_counter()
        if not cfg.resume and run_dir.exists():
            set_aside(run_dir, "is replaced (--resume=false)", "previous")
        if trained_steps(run_dir) < steps_wanted(cfg):
            print(f"[{task}] training flow_base on {cfg.demos / task} ...", flush=True)
            train(cfg, task, cfg.demos / task, run_dir)
        trained = time.perf_counter()
        if cfg.eval_episodes == 0:
            print(f"[{task}] trained in {(trained - start) / 60:.1f} min: {checkpoint(run_dir)}", flush=True)
            continue
        image_size = json.loads((checkpoint(run_dir) / "config.json").read_text())["image_size"]
        print(f"[{task}] evaluating over {cfg.eval_episodes} episodes ...", flush=True)
        result = evaluate(cfg, task, checkpoint(run_dir), image_size)
        rows.append({"task": task, **result, "success_rate": result["successes"] / result["episodes"],
                     "train_min": (trained - start) / 60, "eval_min": (time.perf_counter() - trained) / 60})
        print(f"[{task}] success {result['successes']}/{result['episodes']}", flush=True)
    if not rows:
        return f"flow_base: trained {len(cfg.tasks)} task(s) in {cfg.output_dir}, none evaluated (--eval_episodes=0)"

    table = ["| task | success rate | successes / episodes | train (min) | eval (min) |", "|---|---|---|---|---|"]
    table += [f"| {r['task']} | {100 * r['success_rate']:.0f} % | {r['successes']} / {r['episodes']} | "
              f"{r['train_min']:.1f} | {r['eval_min']:.1f} |" for r in rows]
    (cfg.output_dir / "success.md").write_text("\n".join(table) + "\n")
    with (cfg.output_dir / "success.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print("\n" + "\n".join(table))
    mean = sum(r["success_rate"] for r in rows) / len(rows)
    return f"\nflow_base: mean success {100 * mean:.0f} % over {len(rows)} task(s); table in {cfg.output_dir / 'success.md'}"
