"""The whole method on one task, from nothing, on a CPU (the command line is
``lerobot-imagine pipeline``, :mod:`lerobot_imagine.commands.pipeline`).

::

    record-demos   scripted-expert demonstrations            → <output_dir>/demos/<Task>
    train-base     lerobot-train of the CPU base (flow_base)  → <output_dir>/base/<Task>
    train          warm-up buffer with the base alone → VTLWM on its frames → Imagine-RL
                   rounds (the fast learner) → lerobot-eval of the
                   base and of the final checkpoint           → <output_dir>/imagine_rl/<Task>

and a last line with the base's and Imagine-RL's success rates.  Every phase is skipped
when its result is on disk, so running the same command again after a kill continues.
The defaults are the quick CPU preset (``configs/pipeline/cpu_quick.json``: fewer
demonstrations, warm-up episodes and gradient steps than the paper); the paper's schedule
is ``lerobot-imagine train`` with its own defaults.

    lerobot-imagine pipeline --config_path=configs/pipeline/cpu_quick.json
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from lerobot_imagine.configs import find_preset
from lerobot_imagine.lerobot_runs import BIN, checkpoint, run
from lerobot_imagine.recording.episode_store import finished_episodes
from lerobot_imagine.recording.record import StopOnSignals, Stopped
from lerobot_imagine.rl.online import OnlineTrainConfig, OnlineTraining, success_summary


@dataclass
class PipelineConfig:
    task: str = "PressButton"
    output_dir: Path = Path("outputs/pipeline")
    #: Expert demonstrations for the base, recorded with this expert noise (successes only).
    demos: int = 40
    demo_noise: float = 0.3
    image_size: int = 64
    base_preset: Path = Path("configs/flow_base/cpu.json")
    base_steps: int = 800
    #: The online loop (``lerobot-imagine train``); its output_dir, task, base and image size
    #: are set by the pipeline.
    rl: OnlineTrainConfig = field(default_factory=lambda: OnlineTrainConfig(
        warmup_episodes=20, warmup_steps=1000, rounds=2, episodes_per_round=10, steps_per_round=600, batch_size=256,
        noise_parameterization="steered_subspace", noise_modes=2,
        world_model_preset=Path("configs/vtlwm/cpu_quick.json"), world_model_steps=200, eval_episodes=50))


def _phase(name: str, start: float) -> None:
    print(f"[{(time.perf_counter() - start) / 60:5.1f} min] {name}", flush=True)


def run_pipeline(cfg: PipelineConfig) -> str:
    """Every phase that has no result on disk yet, in order; the closing one-line summary.  A
    signal during the recording raises :class:`~lerobot_imagine.recording.record.Stopped`
    once the finished demonstrations are saved."""
    start = time.perf_counter()
    task, out = cfg.task.removesuffix("-v0"), cfg.output_dir
    demos = out / "demos"
    recorded = finished_episodes(demos / task)
    if recorded < cfg.demos:
        _phase(f"recording {cfg.demos - recorded} expert demonstrations of {task} "
               f"(log: {out / 'logs' / 'record.log'})", start)
        try:
            # A signal stops the recorder (killed, it loses only the episode in progress) and the pipeline.
            with StopOnSignals(at_once=True):
                run([str(BIN / "lerobot-imagine"), "record-demos", f"--tasks=[{task}]",
                     f"--episodes={cfg.demos - recorded}", f"--root={demos}", f"--noise={cfg.demo_noise}",
                     "--keep=success", f"--image_height={cfg.image_size}", f"--image_width={cfg.image_size}",
                     "--video=false", f"--resume={str(recorded > 0).lower()}"], out / "logs" / "record.log")
        except Stopped as exc:
            print(f"Stopped by {exc}: {finished_episodes(demos / task)} demonstration(s) of {task} are saved; the same "
                  f"command continues.", flush=True)
            raise
    base = out / "base" / task
    if not (checkpoint(base) / "model.safetensors").is_file():
        _phase(f"training the base policy, {cfg.base_steps} steps (log: {out / 'base' / f'{task}.train.log'})", start)
        run([str(BIN / "lerobot-imagine"), "train-base", f"--tasks=[{task}]", f"--demos={demos}",
             f"--output_dir={out / 'base'}", f"--preset={find_preset(cfg.base_preset)}", f"--steps={cfg.base_steps}",
             "--eval_episodes=0"], out / "logs" / "train_base.log")
    rl = cfg.rl
    rl.task, rl.base_policy_path, rl.image_size = task, str(base), cfg.image_size
    rl.output_dir, rl.resume = out / "imagine_rl" / task, True
    _phase(f"{rl.method}: warm-up buffer{', VTLWM' if rl.use_world_model else ''}, rounds, evaluation", start)
    rl.output_dir.mkdir(parents=True, exist_ok=True)
    loop = OnlineTraining(rl)
    rows, results = loop.run_and_evaluate()
    minutes = (time.perf_counter() - start) / 60
    return (f"{task} pipeline in {minutes:.1f} min: {len(rows) - 1} {rl.method} round(s), {loop.episodes} RL "
            f"episodes, {rows[-1]['steps']} gradient steps" + success_summary(results) + f"; results in {out}")
