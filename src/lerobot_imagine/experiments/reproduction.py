"""The paper's experiments in the simulator, phase by phase (the command line is
``lerobot-imagine reproduce``, :mod:`lerobot_imagine.commands.reproduce`).

For every task (``T``) and RL seed (``k``), the paper's protocol::

    T/demos                       record-demos: 100 scripted-expert demonstrations (successes)
    T/base/flow_base              train-base: the frozen base (π0's noise-to-chunk map, CPU size)
    T/base/ta_vla                 train-base: the TA-VLA-style base (torque history token +
                                  auxiliary torque prediction), same demonstrations
    T/eval/flow_base, …/ta_vla    lerobot-eval, 50 trials on the task's evaluation seeds
    T/warmup/seed<k>              50 episodes of the base alone (w ~ N(0, I)), shared by every
                                  RL method of seed k (each run gets a copy of the buffer)
    T/vtlwm                       the frozen VTLWM, trained on the seed-0 warm-up frames
    T/heldout                     held-out base episodes (both outcomes), on seeds nothing else uses
    T/world_model                 eval-world-model on them: tables, horizon curves, torque and
                                  decoded visual predictions (results/world_model/T/)
    T/rl/<method>/seed<k>         lerobot-imagine train: ≤ 5000 warm-up steps, then ``rounds``
                                  rounds of 10 episodes each followed by an update (dsrl,
                                  imagine_rl, and the ablations imagine_rl-no_confidence,
                                  -no_torque, -history_only, -future_only on the ablation tasks)
    T/eval/<method>/seed<k>       lerobot-eval of the checkpoint after ``rounds`` rounds
    T/rl/<method>/seed<k>/to_round<R>   the curve task's DSRL and Imagine-RL runs continued
                                  to ``curve_rounds`` rounds (its own phase, so that no phase
                                  runs twice as long as the others)
    T/curve/<method>/seed<k>/round<r>   the curve task's checkpoints after r rounds (up to 10)
    T/critic_discrimination/seed<k>     ΔQ of the DSRL and Imagine-RL critics on T/heldout

Every method of a task is evaluated on the same seeds, so on the same initial object
poses.  Each finished phase leaves a record (results, wall time, commit, machine) under
``<results_dir>/phases/`` (:mod:`lerobot_imagine.experiments.phase_records`); a phase with a
record is never run again, and a killed phase continues from what its commands left in
``output_dir``.  After every phase the tables and figures in ``results_dir`` are made anew
from the records (:mod:`lerobot_imagine.experiments.report`).  ``--only`` runs the phases
whose ids match one of its comma-separated patterns, with or without the task in front
(``--only=PressButton/*,demos``), and the unfinished phases they need.  Records are
committed and outputs are not: a checkout whose ``output_dir`` lacks what a finished phase
left (its checkpoint, its buffer) stops before running a phase that needs it, naming both;
``--redo_lost=true`` runs that phase again and retires every phase made from its old
outputs (:mod:`lerobot_imagine.experiments.phase_plan`).

    lerobot-imagine reproduce --config_path=configs/reproduce/cpu.json

``output_dir`` holds the large artefacts (datasets, checkpoints, buffers); ``results_dir``
only small tables, figures and records, meant to be committed.
"""

from __future__ import annotations

import fnmatch
import json
import shutil
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from lerobot_imagine.analysis.critic_discrimination import CriticDiscriminationConfig, analyse_task, collect_held_out
from lerobot_imagine.configs import find_preset
from lerobot_imagine.envs import TASKS
from lerobot_imagine.experiments.methods import ABLATIONS, BASES, RL_METHODS
from lerobot_imagine.experiments.phase_plan import Phase, plan, plan_table, retire
from lerobot_imagine.experiments.phase_records import PhaseRecords
from lerobot_imagine.experiments.report import write_report
from lerobot_imagine.frozen_bases import load_frozen_base
from lerobot_imagine.lerobot_runs import (
    BIN,
    checkpoint,
    checkpoint_of,
    last_logged_metrics,
    lerobot_eval,
    run,
    train_to,
    trained_steps,
)
from lerobot_imagine.recording.episode_store import finished_episodes
from lerobot_imagine.rl.buffer import transition_episodes
from lerobot_imagine.rl.collect import base_latent
from lerobot_imagine.rl.online import OnlineTrainConfig, OnlineTraining

HELD_OUT_WITH = ("base", "expert")


@dataclass
class ReproduceConfig:
    """The paper's protocol (Section Experiments), for each of ``tasks``.

    Fields:
        tasks: the tasks (default: all four).
        output_dir: datasets, checkpoints and replay buffers (large; not committed).
        results_dir: records, tables and figures (small; committed).
        demos, demo_noise, demo_seed: demonstrations per task (successes only), the expert's
            noise, and the seed of the first attempt.
        image_size: square camera images of every dataset and buffer.
        base_preset, torque_aware_preset, base_steps: the ``train-base`` presets of the base
            and of the TA-VLA-style base, and their steps (None: the preset's).
        world_model_preset, world_model_steps: the VTLWM's ``lerobot-train`` preset and steps.
        rl: the online loop (``lerobot-imagine train``): its schedule (warm-up episodes and
            steps, ``rounds`` of ``episodes_per_round``, steps per round), learner, rewards,
            noise parameterization and episode length; task, base, seed, output and
            evaluation are set per phase.
        seeds: RL seeds per method; seed k collects from episode seeds ``k · seed_stride``.
        curve_task, curve_rounds, curve_every: the task whose DSRL and Imagine-RL runs go on
            to ``curve_rounds`` rounds, evaluated every ``curve_every`` rounds (None: no curve).
        eval_episodes, eval_seed, eval_batch_size: ``lerobot-eval`` trials per policy, from
            seed ``eval_seed`` for every method of a task.
        heldout_with, heldout_with_per_task, heldout_per_outcome, heldout_episodes,
            heldout_expert_noise, heldout_seed: who acts in the held-out episodes (``base`` or
            the noisy scripted ``expert``; ``heldout_with_per_task`` names it for single tasks,
            as for a task whose base rarely succeeds), until each outcome has
            ``heldout_per_outcome`` (at most ``heldout_episodes`` episodes), from seed
            ``heldout_seed``, each one as long as the task's own time-out (whatever
            ``rl.episode_length`` is).
        decoder_steps: the world-model analysis's pixel decoder steps (None: its default).
        ablation_tasks, ablations, ablation_seeds: Imagine-RL with one part of the critic
            removed (``no_confidence``, ``no_torque``, ``history_only``, ``future_only``).
        only: run only the phases whose id matches one of these comma-separated ``fnmatch``
            patterns, with or without the task in front (``--only=PressButton/*,demos``
            runs every PressButton phase and every task's demonstrations; empty: every phase),
            and the unfinished phases they need.
        redo_lost: run again the finished phases whose outputs are gone from ``output_dir``
            but which a phase still to run needs, and retire (move under ``retired/<time>/``)
            the records and outputs of every phase made from their old outputs, so that they
            run again too.  False: stop, naming them
            (:mod:`lerobot_imagine.experiments.phase_plan`).
        dry_run: print what the call would do (every phase it goes through, its state and the
            mean wall time of the finished phases of its kind) and run nothing.
        device: where everything runs.
    """

    tasks: list[str] = field(default_factory=lambda: list(TASKS))
    output_dir: Path = Path("outputs/reproduce")
    results_dir: Path = Path("results")
    demos: int = 100
    demo_noise: float = 0.3
    demo_seed: int = 600_000
    image_size: int = 64
    base_preset: Path = Path("configs/flow_base/cpu.json")
    torque_aware_preset: Path = Path("configs/flow_base/cpu_torque_aware.json")
    base_steps: int | None = None
    world_model_preset: Path = Path("configs/vtlwm/cpu.json")
    world_model_steps: int | None = None
    rl: OnlineTrainConfig = field(default_factory=lambda: OnlineTrainConfig(
        warmup_episodes=50, warmup_steps=5000, rounds=5, episodes_per_round=10, steps_per_round=500,
        batch_size=256, noise_parameterization="steered_subspace", noise_modes=2, eval_episodes=0))
    seeds: int = 3
    seed_stride: int = 10_000
    curve_task: str | None = "PressButton"
    curve_rounds: int = 10
    curve_every: int = 2
    eval_episodes: int = 50
    eval_seed: int = 700_000
    eval_batch_size: int = 10
    heldout_with: str = "base"
    heldout_with_per_task: dict[str, str] = field(default_factory=dict)
    heldout_per_outcome: int = 10
    heldout_episodes: int = 100
    heldout_expert_noise: float = 1.0
    heldout_seed: int = 800_000
    decoder_steps: int | None = None
    ablation_tasks: list[str] = field(default_factory=lambda: ["PressButton", "PegInHole"])
    ablations: list[str] = field(default_factory=lambda: list(ABLATIONS))
    ablation_seeds: int = 1
    only: str = ""
    redo_lost: bool = False
    dry_run: bool = False
    device: str = "cpu"

    def __post_init__(self):
        self.tasks = [t.removesuffix("-v0") for t in self.tasks]
        unknown = [t for t in [*self.tasks, *self.ablation_tasks, *([self.curve_task] if self.curve_task else []),
                               *self.heldout_with_per_task] if t not in TASKS]
        if unknown:
            raise ValueError(f"Unknown task(s) {unknown}; expected some of {list(TASKS)}.")
        if self.curve_task is not None and self.curve_task not in self.tasks:
            raise ValueError(f"curve_task={self.curve_task} is not among tasks={self.tasks}.")
        if bad := [a for a in self.ablations if a not in ABLATIONS]:
            raise ValueError(f"Unknown ablation(s) {bad}; expected some of {list(ABLATIONS)}.")
        for task, who in [("every task", self.heldout_with), *self.heldout_with_per_task.items()]:
            if who not in HELD_OUT_WITH:
                raise ValueError(f"The held-out episodes of {task} are acted by one of {list(HELD_OUT_WITH)}, "
                                 f"not {who!r} (heldout_with, heldout_with_per_task).")
        if min(self.seeds, self.demos, self.eval_episodes, self.curve_every) < 1:
            raise ValueError("seeds, demos, eval_episodes and curve_every must each be at least 1.")
        if self.curve_task is not None and self.curve_rounds < self.rl.rounds:
            raise ValueError(f"curve_rounds={self.curve_rounds} is below rl.rounds={self.rl.rounds}: the curve "
                             f"runs continue the main runs.")
        collected = self.seeds * self.seed_stride
        for name, first in (("eval_seed", self.eval_seed), ("heldout_seed", self.heldout_seed),
                            ("demo_seed", self.demo_seed)):
            if first < collected:
                raise ValueError(f"{name}={first} overlaps the RL runs' episode seeds 0..{collected - 1} "
                                 f"(seeds × seed_stride); choose seeds nothing else uses.")
        per_run = self.rl.warmup_episodes + max(self.curve_rounds, self.rl.rounds) * self.rl.episodes_per_round
        if per_run > self.seed_stride:
            raise ValueError(f"seed_stride={self.seed_stride} is smaller than one run's {per_run} episodes.")

    def held_out_with(self, task: str) -> str:
        """Who acts in the task's held-out episodes."""
        return self.heldout_with_per_task.get(task, self.heldout_with)

    def continues(self, task: str, method: str) -> bool:
        """Whether the run of ``method`` on ``task`` goes on after ``rl.rounds`` rounds, to
        ``curve_rounds`` (the curve task's DSRL and Imagine-RL)."""
        return task == self.curve_task and method in RL_METHODS and self.curve_rounds > self.rl.rounds

    def curve_points(self) -> list[int]:
        """The rounds after which the curve task's runs are evaluated."""
        return sorted({*range(0, self.curve_rounds + 1, self.curve_every), self.rl.rounds})

    def steps_after(self, rounds: int) -> int:
        return self.rl.warmup_steps + rounds * self.rl.steps_per_round


def _rate(r: dict) -> str:
    return f"{r['successes']}/{r['episodes']} ({100 * r['successes'] / r['episodes']:.0f} %)"


class Reproduction:
    """The phases of one configuration, in the order they run."""

    def __init__(self, cfg: ReproduceConfig):
        self.cfg = cfg
        self.out = cfg.output_dir.resolve()
        self.records = PhaseRecords(cfg.results_dir)

    def report(self) -> list[Path]:
        c = self.cfg
        return write_report(c.results_dir, self.records.all(), c.curve_task, c.rl.rounds, c.rl.episodes_per_round)

    # ---- where things are --------------------------------------------------------------------
    def demos(self, task: str) -> Path:
        return self.out / task / "demos"

    def base_run(self, task: str, base: str) -> Path:
        """The ``lerobot-train`` run of a base (``train-base`` writes ``<output_dir>/<Task>``)."""
        return self.out / task / "base" / base / task

    def warmup(self, task: str, seed: int) -> Path:
        return self.out / task / "warmup" / f"seed{seed}"

    def rl_run(self, task: str, method: str, seed: int) -> Path:
        return self.out / task / "rl" / method / f"seed{seed}"

    # ---- settings that decide each kind of phase ------------------------------------------------
    def _eval_settings(self) -> dict:
        c = self.cfg
        return {"eval_episodes": c.eval_episodes, "eval_seed": c.eval_seed, "episode_length": c.rl.episode_length}

    def _base_settings(self, base: str) -> dict:
        c = self.cfg
        preset = c.base_preset if base == "flow_base" else c.torque_aware_preset
        return {"demos": c.demos, "demo_noise": c.demo_noise, "image_size": c.image_size,
                "preset": json.loads(find_preset(preset).read_text()), "steps": c.base_steps}

    def _rl_settings(self, rounds: int) -> dict:
        rl = self.cfg.rl
        return {"base": self._base_settings("flow_base"), "world_model_steps": self.cfg.world_model_steps,
                "schedule": {"warmup_episodes": rl.warmup_episodes, "warmup_steps": rl.warmup_steps,
                             "rounds": rounds, "episodes_per_round": rl.episodes_per_round,
                             "steps_per_round": rl.steps_per_round, "batch_size": rl.batch_size},
                "noise": rl.noise_parameterization_config.fields(), "learner": asdict(rl.learner),
                "rewards": asdict(rl.rewards), "episode_length": rl.episode_length,
                "preset": json.loads(find_preset(rl.preset).read_text())}

    # ---- the phases ------------------------------------------------------------------------------
    def phases(self) -> Iterator[Phase]:
        """Stage by stage across the tasks, so that one seed of every task is complete
        before the next seeds start."""
        c = self.cfg
        for task in c.tasks:
            yield self.record_demos(task)
        for task in c.tasks:
            for base in BASES:
                yield self.train_base(task, base)
                yield self.evaluate(task, base, None, c.rl.rounds)
        for task in c.tasks:
            yield self.collect_warmup(task, 0)
            yield self.train_world_model(task)
            yield self.collect_held_out(task)
            yield self.analyse_world_model(task)
        for seed in range(c.seeds):
            for task in c.tasks:
                if seed > 0:
                    yield self.collect_warmup(task, seed)
                for method in RL_METHODS:
                    yield self.train_rl(task, method, seed)
                    yield self.evaluate(task, method, seed, c.rl.rounds)
                yield self.discriminate(task, seed)
        for seed in range(c.seeds):
            if c.curve_task is not None:
                for method in RL_METHODS:
                    if c.continues(c.curve_task, method):
                        yield self.train_rl(c.curve_task, method, seed, c.curve_rounds)
                    for r in c.curve_points():
                        if r != c.rl.rounds:  # that checkpoint's evaluation is the main one
                            yield self.evaluate(c.curve_task, method, seed, r, curve=True)
        for seed in range(c.ablation_seeds):
            for task in (t for t in c.ablation_tasks if t in c.tasks):
                for ablation in c.ablations:
                    yield self.train_rl(task, f"imagine_rl-{ablation}", seed)
                    yield self.evaluate(task, f"imagine_rl-{ablation}", seed, c.rl.rounds)

    def record_demos(self, task: str) -> Phase:
        c = self.cfg
        root = self.demos(task)

        def work() -> dict:
            recorded = finished_episodes(root / task)
            if recorded < c.demos:
                run([str(BIN / "lerobot-imagine"), "record-demos", f"--tasks=[{task}]",
                     f"--episodes={c.demos - recorded}", f"--root={root}", f"--noise={c.demo_noise}",
                     "--keep=success", f"--seed={c.demo_seed}", f"--image_height={c.image_size}",
                     f"--image_width={c.image_size}", "--video=false", f"--resume={str(recorded > 0).lower()}"],
                    self.out / task / "logs" / "record_demos.log")
            return {"episodes": finished_episodes(root / task)}

        return Phase(f"{task}/demos", {"demos": c.demos, "demo_noise": c.demo_noise, "demo_seed": c.demo_seed,
                                       "image_size": c.image_size}, work,
                     lambda r: f"{r['episodes']} successful demonstrations", leaves=(root / task,), writes=(root,))

    def train_base(self, task: str, base: str) -> Phase:
        c = self.cfg
        run_dir = self.base_run(task, base)
        preset = c.base_preset if base == "flow_base" else c.torque_aware_preset

        def work() -> dict:  # train-base continues a killed run, and skips a finished one
            steps = [] if c.base_steps is None else [f"--steps={c.base_steps}"]
            run([str(BIN / "lerobot-imagine"), "train-base", f"--tasks=[{task}]", f"--demos={self.demos(task)}",
                 f"--output_dir={run_dir.parent}", f"--preset={find_preset(preset)}", "--eval_episodes=0", *steps],
                self.out / task / "logs" / f"train_{base}.log")
            metrics = last_logged_metrics(run_dir.parent / f"{task}.train.log")
            return {"steps": trained_steps(run_dir), "loss": metrics.get("loss")}

        return Phase(f"{task}/base/{base}", self._base_settings(base), work,
                     lambda r: f"{r['steps']} steps" + ("" if r["loss"] is None else f", last logged loss {r['loss']:.3g}"),
                     needs=(f"{task}/demos",), leaves=(checkpoint(run_dir),), writes=(run_dir.parent,))

    def evaluate(self, task: str, method: str, seed: int | None, rounds: int, curve: bool = False) -> Phase:
        c = self.cfg
        if method in BASES:
            phase_id, policy, mode = f"{task}/eval/{method}", checkpoint(self.base_run(task, method)), None
            settings = {**self._eval_settings(), "base": self._base_settings(method)}
            needs = f"{task}/base/{method}"
        else:
            kind = f"curve/{method}/seed{seed}/round{rounds}" if curve else f"eval/{method}/seed{seed}"
            phase_id = f"{task}/{kind}"
            policy = checkpoint_of(self.rl_run(task, method, seed) / "train", c.steps_after(rounds))
            policy, mode = policy / "pretrained_model", "sample"
            trained_to = c.rl.rounds if rounds <= c.rl.rounds else c.curve_rounds  # the phase that made it
            settings = {**self._eval_settings(), "rounds": rounds, "action_mode": mode,
                        "run": self._rl_settings(trained_to)}
            needs = self.train_rl(task, method, seed, trained_to).id
        key = phase_id.replace("/", "_")

        def work() -> dict:
            result = lerobot_eval(policy, task, c.image_size, c.eval_episodes, self.out / task / "eval" / key,
                                  self.out / task / "logs" / f"{key}.log", c.eval_batch_size, c.device,
                                  c.rl.episode_length, c.eval_seed, mode)
            return {**result, "action_mode": mode or "base, w ~ N(0, I)", "rounds": None if method in BASES else rounds,
                    "online_episodes": None if method in BASES else rounds * c.rl.episodes_per_round}

        return Phase(phase_id, settings, work, lambda r: f"success {_rate(r)}", needs=(needs,),
                     writes=(self.out / task / "eval" / key,))

    def _loop_config(self, task: str, out: Path, seed: int, **fields) -> OnlineTrainConfig:
        c = self.cfg
        return replace(c.rl, task=task, base_policy_path=str(self.base_run(task, "flow_base")), output_dir=out,
                       resume=True, seed=seed * c.seed_stride, image_size=c.image_size, eval_episodes=0,
                       device=c.device, **fields)

    def collect_warmup(self, task: str, seed: int) -> Phase:
        c = self.cfg
        out = self.warmup(task, seed)

        def work() -> dict:
            loop = OnlineTraining(self._loop_config(task, out, seed, use_world_model=False))
            try:
                loop.collect(c.rl.warmup_episodes, base_latent(loop.noise_param),
                             f"{task} warm-up episodes, seed {seed} (base alone)")
            finally:
                loop.env.close()
            outcomes = list(transition_episodes(out / "buffer")[1].values())
            return {"episodes": len(outcomes), "successes": sum(o["success"] for o in outcomes)}

        settings = {"warmup_episodes": c.rl.warmup_episodes, "seed": seed * c.seed_stride,
                    "noise": c.rl.noise_parameterization_config.fields(), "episode_length": c.rl.episode_length,
                    "rewards": asdict(c.rl.rewards), "base": self._base_settings("flow_base")}
        return Phase(f"{task}/warmup/seed{seed}", settings, work, lambda r: f"base alone: success {_rate(r)}",
                     needs=(f"{task}/base/flow_base",), leaves=(out / "buffer",), writes=(out,))

    def train_world_model(self, task: str) -> Phase:
        c = self.cfg
        run_dir = self.out / task / "vtlwm"
        preset = find_preset(c.world_model_preset)
        steps = c.world_model_steps if c.world_model_steps is not None else json.loads(preset.read_text())["steps"]

        def work() -> dict:
            fresh = [str(BIN / "lerobot-train"), f"--config_path={preset}", "--dataset.repo_id=local/buffer_frames",
                     f"--policy.device={c.device}", f"--policy.image_size={c.image_size}", "--job_name=vtlwm"]
            train_to(run_dir, steps, fresh, [f"--dataset.root={self.warmup(task, 0) / 'buffer' / 'frames'}"],
                     self.out / task / "logs" / "vtlwm.log")
            return {"steps": trained_steps(run_dir)}

        return Phase(f"{task}/vtlwm", {"preset": json.loads(preset.read_text()), "steps": steps,
                                       "warmup": self.collect_warmup(task, 0).settings}, work,
                     lambda r: f"{r['steps']} steps", needs=(f"{task}/warmup/seed0",), leaves=(checkpoint(run_dir),),
                     writes=(run_dir,))

    def _held_out_config(self, task: str) -> CriticDiscriminationConfig:
        c = self.cfg
        return CriticDiscriminationConfig(
            tasks=[task], held_out=str(self.out / task / "heldout"), per_outcome=c.heldout_per_outcome,
            collect_episodes=c.heldout_episodes, collect_with=c.held_out_with(task), expert_noise=c.heldout_expert_noise,
            image_size=c.image_size, seed=c.heldout_seed, device=c.device)

    def collect_held_out(self, task: str) -> Phase:
        c = self.cfg

        def work() -> dict:
            held_out = self._held_out_config(task)
            base = load_frozen_base(str(self.base_run(task, "flow_base")), device=c.device)
            noise_param = c.rl.noise_parameterization_config.build(base.chunk_size, base.action_dim)
            root = collect_held_out(held_out, task, base, noise_param)
            outcomes = list(transition_episodes(root)[1].values())
            return {"episodes": len(outcomes), "successes": sum(o["success"] for o in outcomes)}

        settings = {"with": c.held_out_with(task), "per_outcome": c.heldout_per_outcome, "max_episodes": c.heldout_episodes,
                    "expert_noise": c.heldout_expert_noise, "seed": c.heldout_seed,
                    "base": self._base_settings("flow_base")}
        root = Path(self._held_out_config(task).held_out)
        return Phase(f"{task}/heldout", settings, work, lambda r: f"{r['episodes']} episodes, {r['successes']} successful",
                     needs=(f"{task}/base/flow_base",), leaves=(root,), writes=(root,))

    def analyse_world_model(self, task: str) -> Phase:
        c = self.cfg
        report = c.results_dir.resolve() / "world_model" / task

        def work() -> dict:
            decoder = [] if c.decoder_steps is None else [f"--decoder_steps={c.decoder_steps}"]
            run([str(BIN / "lerobot-imagine"), "eval-world-model",
                 f"--world_model_path={checkpoint(self.out / task / 'vtlwm')}",
                 f"--heldout=[{self.out / task / 'heldout' / 'frames'}]",
                 f"--train=[{self.warmup(task, 0) / 'buffer' / 'frames'}]", f"--output_dir={report}", *decoder],
                self.out / task / "logs" / "eval_world_model.log")
            return {name: _read_csv(report / f"{name}.csv")
                    for name in ("world_model_eval", "world_model_horizon", "visual_predictions")}

        return Phase(f"{task}/world_model", {"vtlwm": self.train_world_model(task).settings,
                                             "heldout": self.collect_held_out(task).settings,
                                             "decoder_steps": c.decoder_steps}, work,
                     lambda r: "VTLWM visual cos " + ", ".join(f"{float(row['visual_cos']):.3f}"
                                                               for row in r["world_model_eval"][:1]),
                     needs=(f"{task}/vtlwm", f"{task}/heldout", f"{task}/warmup/seed0"), writes=(report,))

    def train_rl(self, task: str, method: str, seed: int, rounds: int | None = None) -> Phase:
        """The run of ``method`` (seed ``seed``) to ``rl.rounds`` rounds, or its continuation
        from there to ``rounds``, in the same folder."""
        c = self.cfg
        rounds = c.rl.rounds if rounds is None else rounds
        out = self.rl_run(task, method, seed)
        ablation = method.partition("-")[2]
        uses_world_model = method != "dsrl"

        def work() -> dict:
            if not (out / "buffer").exists():  # the seed's warm-up, the same for every method
                out.mkdir(parents=True, exist_ok=True)
                partial = out / "buffer.partial"
                shutil.rmtree(partial, ignore_errors=True)
                shutil.copytree(self.warmup(task, seed) / "buffer", partial, symlinks=True)
                partial.rename(out / "buffer")
            fields = {"use_world_model": uses_world_model, "rounds": rounds,
                      **(ABLATIONS[ablation]["fields"] if ablation else {})}
            if uses_world_model:
                fields["world_model_path"] = str(checkpoint(self.out / task / "vtlwm"))
            loop = OnlineTraining(self._loop_config(task, out, seed, **fields))
            try:
                rows = loop.run()
            finally:
                loop.env.close()
            return {"rounds": rows}

        settings = {**self._rl_settings(rounds), "method": method, "seed": seed,
                    "warmup": self.collect_warmup(task, seed).settings}
        needs = [f"{task}/warmup/seed{seed}", f"{task}/base/flow_base"]
        if uses_world_model:
            settings["vtlwm"] = self.train_world_model(task).settings
            needs.append(f"{task}/vtlwm")
        phase_id = f"{task}/rl/{method}/seed{seed}"
        evaluated = [r for r in (c.curve_points() if c.continues(task, method) else [c.rl.rounds]) if r <= c.rl.rounds]
        writes = (out,)
        if rounds > c.rl.rounds:  # the continuation: it needs the first rounds, and shares their folder
            needs, writes = [phase_id], ()
            phase_id = f"{phase_id}/to_round{rounds}"
            evaluated = [r for r in c.curve_points() if r > c.rl.rounds]
        return Phase(phase_id, settings, work,
                     lambda r: "round successes " + " ".join(str(row["successes"]) for row in r["rounds"][1:]),
                     needs=tuple(needs), writes=writes,
                     leaves=tuple(checkpoint_of(out / "train", c.steps_after(r)) / "pretrained_model" for r in evaluated))

    def discriminate(self, task: str, seed: int) -> Phase:
        c = self.cfg
        steps = c.steps_after(c.rl.rounds)

        def work() -> dict:
            held_out = replace(self._held_out_config(task), collect_episodes=0,
                               imagine_rl=str(checkpoint_of(self.rl_run(task, "imagine_rl", seed) / "train", steps)
                                              / "pretrained_model"),
                               dsrl=str(checkpoint_of(self.rl_run(task, "dsrl", seed) / "train", steps)
                                        / "pretrained_model"))
            result = analyse_task(held_out, task)
            return {"successes": result["successes"], "failures": result["failures"],
                    "delta_q": {name: result[name] for name in result["final"]},
                    "final": {name: {"values": final.tolist(), "success": outcome.tolist()}
                              for name, (final, outcome) in result["final"].items()}}

        settings = {"heldout": self.collect_held_out(task).settings, "rounds": c.rl.rounds,
                    "dsrl": self.train_rl(task, "dsrl", seed).settings,
                    "imagine_rl": self.train_rl(task, "imagine_rl", seed).settings}
        return Phase(f"{task}/critic_discrimination/seed{seed}", settings, work,
                     lambda r: "ΔQ " + ", ".join(f"{k} {v:.3f}" for k, v in r["delta_q"].items()),
                     needs=(f"{task}/heldout", f"{task}/rl/dsrl/seed{seed}", f"{task}/rl/imagine_rl/seed{seed}"))


def _read_csv(path: Path) -> list[dict]:
    import csv

    with path.open() as f:
        return list(csv.DictReader(f))


class ReproductionRefused(Exception):
    """A call that cannot start (lost outputs without ``--redo_lost``, a finished phase with
    other settings), with the reason and what to do."""


def chosen_phases(every: list[Phase], only: str) -> list[Phase]:
    """The phases whose ids match one of ``only``'s comma-separated patterns, with or without
    the task in front (every phase when ``only`` is empty)."""
    patterns = [p.strip() for p in only.split(",") if p.strip()]
    return [phase for phase in every if not patterns or any(
        fnmatch.fnmatchcase(phase.id, pattern) or fnmatch.fnmatchcase(phase.id, f"*/{pattern}") for pattern in patterns)]


def reproduce(cfg: ReproduceConfig) -> str:
    """Run the chosen phases that are not finished, in order, the report made anew after each;
    the closing one-line summary (with ``dry_run``, the plan table instead, and nothing runs).
    Everything a call would refuse is checked before any phase runs."""
    start = time.perf_counter()
    reproduction = Reproduction(cfg)
    every = list(reproduction.phases())
    chosen = chosen_phases(every, cfg.only)
    todo = plan(every, chosen, reproduction.records)
    if cfg.dry_run:
        return plan_table(todo, reproduction.records)
    if todo.lost:
        lost = "; ".join(f"{phase} ({', '.join(map(str, missing))}, needed by {user})"
                         for phase, (missing, user) in todo.lost.items())
        made_from = [phase for phase in todo.stale if phase not in todo.lost and reproduction.records.get(phase)]
        if not cfg.redo_lost:
            raise ReproductionRefused(
                f"finished phases whose outputs are gone from {cfg.output_dir}: {lost}. Run again with "
                f"--redo_lost=true to run them again; the {len(made_from)} finished phase(s) made from their "
                f"outputs ({', '.join(made_from) or 'none'}) are then retired and run again too.")
        folders = retire([phase for phase in every if phase.id in todo.stale], reproduction.records,
                         cfg.results_dir, cfg.output_dir)
        print(f"reproduce: running again {', '.join(todo.lost)}, whose outputs are gone; retired "
              f"{len(made_from)} finished phase(s) made from them ({', '.join(made_from) or 'none'}) to "
              f"{folders['results']} (their outputs to {folders['outputs']})", flush=True)
        todo = plan(every, chosen, reproduction.records)
    if todo.added:
        print(f"reproduce: also running the unfinished phase(s) that the chosen ones need: {', '.join(todo.added)}",
              flush=True)
    by_id = {phase.id: phase for phase in every}
    for phase in [*todo.phases, *(by_id[used] for used in todo.used)]:  # before anything runs
        try:
            reproduction.records.check_settings(phase.id, phase.settings)
        except ValueError as exc:  # finished with other settings: say which, without a traceback
            raise ReproductionRefused(str(exc)) from None
    ran = finished = 0
    for number, phase in enumerate(todo.phases, start=1):
        if reproduction.records.get(phase.id) is not None:
            finished += 1
            continue
        print(f"[{(time.perf_counter() - start) / 60:6.1f} min] ({number}/{len(todo.phases)}) {phase.id} ...", flush=True)
        record, _ = reproduction.records.run(phase.id, phase.settings, phase.work)
        print(f"[{(time.perf_counter() - start) / 60:6.1f} min] {phase.id}: {phase.describe(record['results'])} "
              f"({record['wall_min']:.1f} min)", flush=True)
        ran += 1
        reproduction.report()
    written = reproduction.report()
    skipped = len(every) - len(todo.phases)
    return (f"reproduce: {ran} phase(s) run in {(time.perf_counter() - start) / 60:.1f} min, {finished} already "
            f"finished" + (f", {skipped} left out by --only" if skipped else "") + f"; {len(written)} tables and "
            f"figures in {cfg.results_dir}")
