"""The online Imagine-RL loop, paper Algorithm 1 (the command line is ``lerobot-imagine
train``, :mod:`lerobot_imagine.commands.train`).  :meth:`OnlineTraining.run` reads as the
algorithm does:

::

    warm-up   collect ``warmup_episodes`` with the base alone (w ~ N(0, I))  ─▶ replay buffer
              train the VTLWM on the buffer's frames (unless --world_model_path is given)
              prepare the world-model inputs, then ``warmup_steps`` gradient steps
    round r   collect ``episodes_per_round`` with the current actor (w ~ π_θ(·|o))
              prepare the world-model inputs, then ``steps_per_round`` more gradient steps
              (a checkpoint per round), and one summary line
    at last   ``lerobot-eval`` of the final checkpoint (in its ``action_mode``) and of the base

Two trainers run the gradient steps (``--trainer``).  ``fast`` (the CPU default) keeps one
:class:`~lerobot_imagine.rl.learner.FastLearner` in this process: the frozen base's
observation features, the candidate chunks and their imagined futures are computed once
per buffer row, so a step runs only the critics and the actor, and it writes LeRobot
checkpoints.  ``lerobot_train`` runs each phase as ``lerobot-train
--policy.type=imagine_rl`` on the buffer's transitions, continued with ``--resume`` in the
next round (the paper preset, ``configs/imagine_rl/paper.json``, with its learned CNN
critic encoders).  Either way ``<output_dir>/train`` is an ordinary LeRobot run whose
checkpoints ``lerobot-eval`` and ``push_to_hub`` take as they are.  Episodes are written to
the buffer as they finish.  Every phase is skipped when its result is already on disk
(episodes in the buffer, optimizer steps in the last checkpoint), so ``--resume=true``
after a kill continues where the run stopped, losing at most the episode or training
phase in progress; it also extends a finished run to more ``rounds``.

    lerobot-imagine train --task=PressButton --base_policy_path=outputs/base/PressButton \\
        --output_dir=outputs/imagine_rl/PressButton
    # DSRL, same code: the critic without the world model
    lerobot-imagine train --task=PressButton --base_policy_path=outputs/base/PressButton \\
        --use_world_model=false --output_dir=outputs/dsrl/PressButton

Outputs: ``rounds.csv`` / ``rounds.md`` (one row per round: success, mean return, losses,
mean Q), ``rounds.png``, ``results.md`` (base vs final success) and the logs of every
LeRobot command under ``logs/``.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import gymnasium as gym
import torch
from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.configs.types import FeatureType
from lerobot.robots import RobotConfig
from lerobot.utils.feature_utils import dataset_to_policy_features

from lerobot_imagine.confidence_intervals import wilson_interval
from lerobot_imagine.configs import find_preset
from lerobot_imagine.dataset_keys import LATENT, OBS_TORQUE
from lerobot_imagine.frozen_bases import FrozenNoiseSteerablePolicy, load_frozen_base, resolve_pretrained_path
from lerobot_imagine.frozen_bases.noise import (
    DEFAULT_KNOTS,
    DEFAULT_MODES,
    DEFAULT_PARAMETERIZATION,
    NoiseParameterizationConfig,
)
from lerobot_imagine.lerobot_runs import (
    BIN,
    LEROBOT_EVAL_SEED,
    checkpoint,
    checkpoint_of,
    last_logged_metrics,
    lerobot_eval,
    phase_metrics,
    relink_last_checkpoint,
    train_to,
    trained_steps,
)
from lerobot_imagine.piper_real_env import make_robot_env
from lerobot_imagine.policies.imagine_rl import ImagineRLConfig, ImagineRLPolicy
from lerobot_imagine.policies.imagine_rl.configuration_imagine_rl import (
    ACTION_MODES,
    WORLD_MODEL_MODALITIES,
    WORLD_MODEL_TOKENS,
    CriticAblation,
)
from lerobot_imagine.policies.vtlwm import VTLWMConfig

from .buffer import ReplayBuffer, transition_episodes
from .collect import (
    actor_latent,
    base_latent,
    collect_episode,
    collect_in_parallel,
    fill_buffer,
    fill_buffer_from,
    make_sim,
    make_vector_sim,
)
from .fingerprints import weights_fingerprint
from .learner import FastLearner, LearnerConfig, buffer_transitions
from .prepare import (
    FILE_NAME,
    check_world_model_type,
    load_world_model,
    prepare_world_model_inputs,
    world_model_inputs_are_current,
)
from .rewards import QueryRewards
from .run_record import check_or_record_run

TRAINERS = ("fast", "lerobot_train")
LOGGED = ("action_critic_loss", "noise_critic_loss", "actor_loss", "temperature", "entropy", "q_action_mean",
          "q_noise_mean")
#: Per round, of the round's own episodes: the critic's Q of the executed chunks against the
#: discounted returns they actually got, and the mean norm of the latents w they ran.
DIAGNOSED = ("q_executed", "realized_return", "noise_norm")


@dataclass
class OnlineTrainConfig:
    task: str = "PressButton"
    #: The frozen base: a ``flow_base`` / ``pi0`` / ``pi05`` / ``smolvla`` run or checkpoint folder, or a hub id.
    base_policy_path: str = "outputs/base/PressButton"
    #: A trained VTLWM; when empty one is trained on the warm-up frames with ``world_model_preset``.
    world_model_path: str | None = None
    #: false: the DSRL baseline (no world model is trained or read).
    use_world_model: bool = True
    output_dir: Path = Path("outputs/imagine_rl")
    #: Continue the run in ``output_dir`` (after a kill, or to add rounds).
    resume: bool = False

    warmup_episodes: int = 50
    #: Gradient steps on the warm-up buffer before the first round (paper: at most 5000).
    warmup_steps: int = 5000
    rounds: int = 5
    episodes_per_round: int = 10
    steps_per_round: int = 500

    #: ``fast``: every gradient step in this process over tables of the frozen models' outputs
    #: (``lerobot_imagine.rl.learner``, the CPU default); ``lerobot_train``: every training
    #: phase a ``lerobot-train --policy.type=imagine_rl`` run on the buffer, continued with --resume.
    trainer: str = "fast"
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    #: ``lerobot-train`` presets: the Imagine-RL policy and optimizer sizes, and the VTLWM.
    preset: Path = Path("configs/imagine_rl/cpu.json")
    world_model_preset: Path = Path("configs/vtlwm/cpu.json")
    #: Override the world-model preset's steps.
    world_model_steps: int | None = None
    #: How the actor's latent w becomes ε: the ``imagine_rl`` policy's fields of the same names
    #: (defaults: ``lerobot_imagine.frozen_bases.noise``); a run's checkpoint made with others is refused.
    noise_parameterization: str = DEFAULT_PARAMETERIZATION
    noise_knots: int = DEFAULT_KNOTS
    noise_modes: int = DEFAULT_MODES
    #: The paper's ablations of the world-model critic: the ``imagine_rl`` policy's fields of
    #: the same names (use_world_model=true only; a run's checkpoint made with others is
    #: refused).  ``confidence_guidance=false``: α ≡ 1 (no residual-confidence bias);
    #: ``world_model_modalities=[z]``: no torque branch (or ``[tau]``);
    #: ``world_model_tokens``: ``history_and_future``, ``history`` (no future tokens) or
    #: ``future`` (no history tokens).
    confidence_guidance: bool = True
    world_model_modalities: list[str] = field(default_factory=lambda: list(WORLD_MODEL_MODALITIES))
    world_model_tokens: str = WORLD_MODEL_TOKENS[0]
    batch_size: int = 64

    #: Sim workers collecting at once (gymnasium's AsyncVectorEnv, one process each); the
    #: base decodes their N observations in one batched call at every query.
    collect_workers: int = 1
    #: Square camera images of the buffer (the base resizes to its own size).
    image_size: int = 64
    #: Time-out in control steps (default: the task's own).
    episode_length: int | None = None
    rewards: QueryRewards = field(default_factory=QueryRewards)
    #: Episode i of the buffer uses seed ``seed + i``; the fast learner's initial weights,
    #: batches and actor samples start from it too, so with one collection worker a run is
    #: repeated (up to float rounding), killed and resumed or not.
    seed: int = 0
    #: ``lerobot-eval`` runs episodes from seeds ``eval_seed``, ``eval_seed + 1``, ...; keep them
    #: apart from the buffer's seeds and from seeds used to tune.
    eval_seed: int = LEROBOT_EVAL_SEED
    #: ``lerobot-eval`` episodes of the final checkpoint and of the base (0: no evaluation).
    eval_episodes: int = 50
    #: How the final checkpoint acts, one ``lerobot-eval`` each over the same seeds:
    #: ``sample`` (w ~ π_θ), ``mean`` (the actor's tanh-bounded mean), ``best_of_k`` (the
    #: action critic picks among K actor samples).
    eval_action_modes: list[str] = field(default_factory=lambda: ["sample"])
    eval_base: bool = True
    eval_batch_size: int = 10
    device: str = "cpu"
    #: Collect on a real (or emulated) ``piper`` robot instead of the simulator
    #: (``--robot.type=piper``); a person ends each episode with the keys s / f / x.  The
    #: closing evaluation runs in the simulator: set ``--eval_episodes=0`` and evaluate on the
    #: robot with ``lerobot-eval --env.type=piper_real``.
    robot: RobotConfig | None = None

    def __post_init__(self):
        if self.warmup_episodes < 1:
            raise ValueError(f"warmup_episodes must be at least 1, got {self.warmup_episodes}.")
        if min(self.rounds, self.episodes_per_round, self.steps_per_round, self.warmup_steps) < 0:
            raise ValueError("rounds, episodes_per_round, steps_per_round and warmup_steps must not be negative.")
        if self.robot is not None and self.eval_episodes:
            raise ValueError(f"eval_episodes={self.eval_episodes}: the closing evaluation runs in the simulator, not on "
                             f"--robot; set --eval_episodes=0 and evaluate on the robot with lerobot-eval "
                             f"--env.type=piper_real.")
        if self.collect_workers < 1:
            raise ValueError(f"collect_workers must be at least 1, got {self.collect_workers}.")
        if self.robot is not None and self.collect_workers > 1:
            raise ValueError(f"collect_workers={self.collect_workers}: one robot collects one episode at a time; "
                             f"parallel workers are simulators (leave --robot out).")
        if self.trainer not in TRAINERS:
            raise ValueError(f"trainer must be one of {list(TRAINERS)}, got {self.trainer!r}.")
        self.noise_parameterization_config  # noqa: B018  (refuses an unknown parameterization by name)
        ablation = self.critic_ablation  # refuses unknown modalities or tokens by name
        if not self.use_world_model and not ablation.is_full:
            raise ValueError(f"{ablation} ablates the world-model critic; --use_world_model=false (DSRL) has none: "
                             f"leave --confidence_guidance, --world_model_modalities and --world_model_tokens at "
                             f"their defaults.")
        unknown = [mode for mode in self.eval_action_modes if mode not in ACTION_MODES]
        if unknown or not self.eval_action_modes:
            raise ValueError(f"eval_action_modes={self.eval_action_modes}: expected one or more of {list(ACTION_MODES)}.")
        collected = range(self.seed, self.seed + self.warmup_episodes + self.rounds * self.episodes_per_round)
        evaluated = range(self.eval_seed, self.eval_seed + self.eval_episodes)
        if self.eval_episodes and max(collected.start, evaluated.start) < min(collected.stop, evaluated.stop):
            raise ValueError(f"eval_seed={self.eval_seed}: the evaluation seeds {evaluated.start}..{evaluated.stop - 1} "
                             f"overlap the buffer's seeds {collected.start}..{collected.stop - 1} (seed={self.seed}); "
                             f"evaluate on seeds the loop never collects from.")

    @property
    def noise_parameterization_config(self) -> NoiseParameterizationConfig:
        return NoiseParameterizationConfig.of(self)

    @property
    def critic_ablation(self) -> CriticAblation:
        return CriticAblation.of(self)

    @property
    def method(self) -> str:
        """The method's name in tables and summaries: Imagine-RL, or DSRL without the world model."""
        return "Imagine-RL" if self.use_world_model else "DSRL"


def _absolute(path: str) -> str:
    """A checkpoint path as saved into the run's configs: local folders made absolute (so
    ``lerobot-eval`` finds them from anywhere), hub ids unchanged."""
    path = resolve_pretrained_path(path)
    return str(Path(path).resolve()) if Path(path).exists() else path


class OnlineTraining:
    """The loop's state is the output folder: ``buffer/`` (the replay buffer),
    ``world_model/`` and ``train/`` (LeRobot runs), ``rounds.csv``."""

    def __init__(self, cfg: OnlineTrainConfig, base: FrozenNoiseSteerablePolicy | None = None,
                 env: gym.Env | None = None):
        """``base`` and ``env`` replace the ones ``cfg`` names (a frozen base already loaded,
        another environment with the piper sim's observations and ``info`` flags)."""
        self.cfg = cfg
        self.out = cfg.output_dir.resolve()
        self.buffer_root = self.out / "buffer"
        self.train_dir = self.out / "train"
        self.logs = self.out / "logs"
        self.base_path = _absolute(cfg.base_policy_path) if base is None else cfg.base_policy_path
        self.preset = find_preset(cfg.preset)
        self.policy_preset = {k: v for k, v in json.loads(self.preset.read_text())["policy"].items() if k != "type"}
        self.world_model_preset = find_preset(cfg.world_model_preset) if self._trains_world_model else None
        if cfg.use_world_model and cfg.world_model_path:
            check_world_model_type(cfg.world_model_path)
        self.base = base if base is not None else load_frozen_base(self.base_path, device=cfg.device)
        check_or_record_run(self.out, cfg.task.removesuffix("-v0"), self.base_path,
                            weights_fingerprint(self.base.policy), cfg.use_world_model)
        for run_dir in (self.out / "world_model", self.train_dir):
            relink_last_checkpoint(run_dir)
        self.check_checkpoint_config()
        self.noise_param = cfg.noise_parameterization_config.build(self.base.chunk_size, self.base.action_dim)
        discount = self.policy_preset.get("discount", ImagineRLConfig.discount)
        cfg.rewards.check_severe_failure_is_worst(discount ** self.base.n_action_steps)
        self.learner: FastLearner | None = None
        if cfg.trainer == "fast" and cfg.learner.threads:
            torch.set_num_threads(cfg.learner.threads)
        if env is not None and cfg.collect_workers > 1:
            raise ValueError(f"collect_workers={cfg.collect_workers} runs its own piper sims; a given env collects "
                             f"alone (collect_workers=1).")
        if env is None and cfg.robot is not None:
            env = make_robot_env(replace(cfg.robot, task=cfg.task.removesuffix("-v0")), cfg.image_size,
                                 episode_length=cfg.episode_length)
        self.env = env if env is not None else make_sim(cfg.task, cfg.image_size, cfg.episode_length)
        self.task = self.env.unwrapped.task_description
        cameras = list(self.env.unwrapped.cameras)
        self.buffer = ReplayBuffer.open(self.buffer_root, cameras, (cfg.image_size, cfg.image_size, 3),
                                        self.noise_param.latent_shape, self.base.noise_shape)

    def check_checkpoint_config(self) -> None:
        """Refuse to continue a run whose last checkpoint maps w to ε, or reads the world model,
        otherwise than the flags."""
        saved = checkpoint(self.train_dir) / "config.json"
        if saved.is_file():
            config = json.loads(saved.read_text())
            NoiseParameterizationConfig.of(config).check_same(
                self.cfg.noise_parameterization_config, f"the checkpoint {saved.parent}",
                "this loop's flags (--noise_parameterization, --noise_knots, --noise_modes)")
            CriticAblation.of(config).check_same(
                self.cfg.critic_ablation, f"the checkpoint {saved.parent}",
                "this loop's flags (--confidence_guidance, --world_model_modalities, --world_model_tokens)")

    @property
    def _trains_world_model(self) -> bool:
        return self.cfg.use_world_model and not self.cfg.world_model_path

    # ---- Algorithm 1 ----------------------------------------------------------------------
    def run_and_evaluate(self) -> tuple[list[dict], dict[str, dict]]:
        """The whole loop, then the evaluation when ``eval_episodes`` > 0."""
        rows = self.run()
        return rows, (self.evaluate() if self.cfg.eval_episodes > 0 else {})

    def run(self) -> list[dict]:
        """Warm-up, world model, rounds of collect and update; one summary row per phase."""
        cfg = self.cfg
        # B ← D_off: warm-up episodes of the frozen base alone, w ~ N(0, I).
        self.collect(cfg.warmup_episodes, base_latent(self.noise_param), "warm-up episodes (base alone)")
        # The frozen world model M_Ω, trained once on the warm-up frames (unless one is given).
        if self._trains_world_model:
            self.train_world_model()
        # Q_a, Q_w and π_θ from the warm-up buffer.
        steps = cfg.warmup_steps
        rows = [self.summary(0, 0, cfg.warmup_episodes, steps, self.train_rl(steps, "train_warmup.log"))]
        self.write_rounds(rows)
        for r in range(1, cfg.rounds + 1):
            # Collect with the current actor, w ~ π_θ(·|o), then update on the grown buffer.
            first = cfg.warmup_episodes + (r - 1) * cfg.episodes_per_round
            if self.episodes < first + cfg.episodes_per_round:
                self.collect(first + cfg.episodes_per_round, self.actor(), f"round {r}/{cfg.rounds} episodes")
            steps = cfg.warmup_steps + r * cfg.steps_per_round
            metrics = self.train_rl(steps, f"train_round_{r:03d}.log")
            rows.append(self.summary(r, first, first + cfg.episodes_per_round, steps, metrics))
            self.write_rounds(rows)
        return rows

    # ---- collection ---------------------------------------------------------------------
    @property
    def episodes(self) -> int:
        return self.buffer.frames.meta.total_episodes

    def collect(self, target: int, choose_latent, desc: str) -> None:
        """Add episodes to the buffer until it holds ``target`` (each one durable as it ends)."""
        cfg = self.cfg
        if cfg.collect_workers > 1:
            def make_envs():
                return make_vector_sim(cfg.task, cfg.image_size, cfg.collect_workers, cfg.episode_length)

            def run_episodes(seeds):
                return collect_in_parallel(make_envs, self.base, self.noise_param, choose_latent, seeds,
                                           self.base.n_action_steps, cfg.rewards)

            fill_buffer_from(self.buffer, self.task, run_episodes, target, cfg.seed, f"{desc}, {cfg.collect_workers} workers")
            return

        def run_episode(seed: int):
            return collect_episode(self.env, self.base, self.noise_param, choose_latent, seed,
                                   self.base.n_action_steps, cfg.rewards)

        fill_buffer(self.buffer, self.task, run_episode, target, cfg.seed, desc)

    def actor(self):
        """The current noise actor (the fast learner's, or the last checkpoint's), sampling
        w ~ π_θ(·|o)."""
        if self.learner is not None:
            return actor_latent(self.learner.policy)
        return actor_latent(ImagineRLPolicy.from_pretrained(checkpoint(self.train_dir), base=self.base))

    # ---- training phases (LeRobot's lerobot-train) --------------------------------------
    @property
    def world_model_path(self) -> str | None:
        if not self.cfg.use_world_model:
            return None
        if self.cfg.world_model_path:
            return _absolute(self.cfg.world_model_path)
        return str(checkpoint(self.out / "world_model"))

    def train_world_model(self) -> None:
        cfg = self.cfg
        fresh = [str(BIN / "lerobot-train"), f"--config_path={self.world_model_preset}",
                 "--dataset.repo_id=local/buffer_frames", f"--policy.device={cfg.device}",
                 f"--policy.image_size={cfg.image_size}", "--job_name=vtlwm"]
        preset_steps = json.loads(self.world_model_preset.read_text()).get("steps", 600)
        steps = cfg.world_model_steps if cfg.world_model_steps is not None else preset_steps
        if trained_steps(self.out / "world_model") < steps:
            print(f"training the VTLWM on {self.episodes} warm-up episodes ({steps} steps) ...", flush=True)
        train_to(self.out / "world_model", steps, fresh, [f"--dataset.root={self.buffer_root / 'frames'}"],
                 self.logs / "world_model.log")

    def prepare(self) -> None:
        """The buffer's world-model inputs, rebuilt unless they were made from this buffer, as
        it is now, and this world model."""
        if self.cfg.use_world_model:
            world_model = load_world_model(self.world_model_path, self.cfg.device)
            if world_model_inputs_are_current(self.buffer_root, world_model):
                print(f"world-model inputs in {self.buffer_root / FILE_NAME} are current", flush=True)
            else:
                prepare_world_model_inputs(self.buffer_root, world_model)

    def train_rl(self, steps: int, log_name: str) -> dict[str, float]:
        """Train the policy until it has ``steps`` gradient steps; the phase's mean losses."""
        if self.cfg.trainer == "fast":
            return self.train_fast(steps)
        return self.train_lerobot(steps, log_name)

    def train_lerobot(self, steps: int, log_name: str) -> dict[str, float]:
        cfg = self.cfg
        fresh = [str(BIN / "lerobot-train"), f"--config_path={self.preset}", "--policy.type=imagine_rl",
                 f"--policy.device={cfg.device}", f"--policy.use_world_model={str(cfg.use_world_model).lower()}",
                 *(f"--policy.{key}={value}" for key, value in cfg.noise_parameterization_config.fields().items()),
                 f"--policy.chunk_size={self.base.chunk_size}", f"--policy.action_dim={self.base.action_dim}",
                 f"--policy.n_action_steps={self.base.n_action_steps}", f"--policy.image_size={cfg.image_size}",
                 "--dataset.repo_id=local/buffer_transitions", f"--batch_size={cfg.batch_size}",
                 "--job_name=imagine_rl"]
        located = [f"--policy.base_policy_path={self.base_path}",
                   f"--dataset.root={self.buffer_root / 'transitions'}"]
        if cfg.use_world_model:
            located += [f"--policy.world_model_path={self.world_model_path}",
                        f"--policy.world_model_inputs_path={self.buffer_root / FILE_NAME}"]
            fresh += self._world_model_sizes() + cfg.critic_ablation.flags("--policy.")
        if trained_steps(self.train_dir) < steps:
            self.prepare()
        train_to(self.train_dir, steps, fresh, located, self.logs / log_name)
        return last_logged_metrics(self.logs / log_name)

    def _world_model_sizes(self) -> list[str]:
        """The critic's world-model sizes, read from the VTLWM's config (local or on the hub)."""
        return [f"--policy.{key}={value}" for key, value in self._world_model_size_fields().items()]

    def _world_model_size_fields(self) -> dict[str, int]:
        config = VTLWMConfig.from_pretrained(self.world_model_path)
        return {"world_model_embed_dim": config.embed_dim, "world_model_history": config.history,
                "world_model_horizon": config.horizon,
                "world_model_torque_dim": config.input_features[OBS_TORQUE].shape[0]}

    # ---- training in this process (the fast learner) ---------------------------------------
    def policy_config(self):
        """The ``imagine_rl`` config of a fresh run: the preset's policy fields, then this
        loop's (the same ones ``lerobot-train`` is given), the features from the buffer."""
        cfg = self.cfg
        fields = dict(self.policy_preset)
        fields.update(device=cfg.device, use_world_model=cfg.use_world_model, base_policy_path=self.base_path,
                      **cfg.noise_parameterization_config.fields(), chunk_size=self.base.chunk_size,
                      action_dim=self.base.action_dim,
                      n_action_steps=self.base.n_action_steps, image_size=cfg.image_size)
        if cfg.use_world_model:
            fields.update(world_model_path=self.world_model_path, world_model_inputs_path=str(self.buffer_root / FILE_NAME),
                          **self._world_model_size_fields(), **cfg.critic_ablation.fields())
        config = ImagineRLConfig(**fields)
        features = dataset_to_policy_features(self.buffer.transitions.meta.features)
        config.output_features = {k: f for k, f in features.items() if f.type is FeatureType.ACTION}
        config.input_features = {k: f for k, f in features.items() if k not in config.output_features}
        return config

    def _start_learner(self) -> FastLearner:
        """The fast learner, continued from the run's last checkpoint when there is one (its
        weights, optimizer and the RNG state the checkpoint was saved with, so the actor's
        samples in the next round are those of a run that was never stopped)."""
        world_model = load_world_model(self.world_model_path, self.cfg.device) if self.cfg.use_world_model else None
        torch.manual_seed(self.cfg.seed)  # the initial weights, and the losses' and actor's draws after them
        policy = ImagineRLPolicy(self.policy_config(), base=self.base, world_model=world_model)
        learner = FastLearner(policy, self.cfg.learner, self.cfg.batch_size, self.cfg.seed)
        if trained_steps(self.train_dir) > 0:
            learner.load(checkpoint(self.train_dir).parent)
        return learner

    def train_fast(self, steps: int) -> dict[str, float]:
        if self.learner is None:
            self.learner = self._start_learner()
        if self.learner.steps >= steps:
            return phase_metrics(checkpoint_of(self.train_dir, steps))
        self.prepare()
        inputs = self.buffer_root / FILE_NAME if self.cfg.use_world_model else None
        self.learner.table.extend(buffer_transitions(self.buffer_root, len(self.learner.table), inputs))
        metrics = self.learner.train(steps - self.learner.steps, f"gradient steps to {steps}")
        self.learner.save(self.train_dir, self.train_config(steps), metrics)
        return metrics

    def train_config(self, steps: int):
        """What a checkpoint of the fast learner records as its ``train_config.json``: the
        buffer it trained on, the policy, the steps (so ``lerobot-train --resume`` could go on)."""
        return TrainPipelineConfig(
            dataset=DatasetConfig(repo_id="local/buffer_transitions", root=str(self.buffer_root / "transitions")),
            policy=self.learner.policy.config, output_dir=self.train_dir, steps=steps,
            batch_size=self.cfg.batch_size, job_name="imagine_rl", seed=self.cfg.seed)

    # ---- reporting ------------------------------------------------------------------------------
    def summary(self, round_index: int, first: int, last: int, steps: int, metrics: dict) -> dict:
        transitions, episodes = transition_episodes(self.buffer_root)
        outcomes = list(episodes.values())[first:last]
        successes = sum(o["success"] for o in outcomes)
        row = {"round": round_index, "episodes": len(outcomes), "successes": successes,
               "success_rate": successes / max(len(outcomes), 1),
               "mean_return": sum(o["return"] for o in outcomes) / max(len(outcomes), 1), "steps": steps,
               **{key: metrics.get(key, float("nan")) for key in LOGGED},
               **self.diagnose([r for o in outcomes for r in o["rows"]], transitions)}
        name = "warm-up" if round_index == 0 else f"round {round_index}/{self.cfg.rounds}"
        losses = " ".join(f"{k} {row[k]:.3g}" for k in (*LOGGED, *DIAGNOSED))
        print(f"{name}: success {successes}/{len(outcomes)} ({100 * row['success_rate']:.0f} %), mean return "
              f"{row['mean_return']:.1f}, {steps} gradient steps, {losses}", flush=True)
        return row

    def diagnose(self, rows: list[int], transitions) -> dict[str, float]:
        """:data:`DIAGNOSED` over the buffer ``rows`` (Q and the return need the fast learner)."""
        latents = torch.stack([torch.as_tensor(w) for w in transitions.hf_dataset.with_format(None)
                               .select(rows)[LATENT]]).flatten(1) if rows else torch.zeros(0, 1)
        out = {"q_executed": float("nan"), "realized_return": float("nan"),
               "noise_norm": latents.norm(dim=1).mean().item() if rows else float("nan")}
        if self.learner is not None and rows and max(rows) < len(self.learner.table):
            out["q_executed"] = self.learner.table.executed_values(rows).mean().item()
            out["realized_return"] = self.learner.table.realized_returns()[rows].mean().item()
        return out

    def write_rounds(self, rows: list[dict]) -> None:
        with (self.out / "rounds.csv").open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        columns = (*LOGGED, *DIAGNOSED)
        head = "| round | episodes | success | mean return | gradient steps | " + " | ".join(columns) + " |"
        lines = [head, "|" + "---|" * (5 + len(columns))]
        for row in rows:
            lines.append(f"| {'warm-up' if row['round'] == 0 else row['round']} | {row['episodes']} | "
                         f"{100 * row['success_rate']:.0f} % | {row['mean_return']:.1f} | {row['steps']} | "
                         + " | ".join(f"{row[k]:.3g}" for k in columns) + " |")
        (self.out / "rounds.md").write_text("\n".join(lines) + "\n")
        plot_rounds(rows, self.out / "rounds.png", f"{self.cfg.task}: {self.cfg.method} rounds")

    # ---- evaluation -----------------------------------------------------------------------------
    def evaluate(self) -> dict[str, dict]:
        """``lerobot-eval`` of the base and of the final checkpoint in each of
        ``eval_action_modes``, over the same seeds; ``results.md`` with Wilson intervals."""
        cfg = self.cfg
        targets = {"base": (Path(self.base_path), None)} if cfg.eval_base else {}
        for mode in cfg.eval_action_modes:
            targets[cfg.method if mode == "sample" else f"{cfg.method} ({mode})"] = (checkpoint(self.train_dir), mode)
        results = {}
        for name, (policy, mode) in targets.items():
            key = name.lower().replace("-", "_").replace(" (", "_").rstrip(")")
            print(f"evaluating {name} over {cfg.eval_episodes} episodes ...", flush=True)
            results[name] = lerobot_eval(policy, cfg.task, cfg.image_size, cfg.eval_episodes, self.out / "eval" / key,
                                         self.logs / f"eval_{key}.log", cfg.eval_batch_size, cfg.device,
                                         cfg.episode_length, cfg.eval_seed, mode)
        seeds = f"seeds {cfg.eval_seed}..{cfg.eval_seed + cfg.eval_episodes - 1}"
        lines = [f"| {cfg.task} ({seeds}) | success rate | 95 % interval | successes / episodes |", "|---|---|---|---|"]
        for name, r in results.items():
            low, high = wilson_interval(r["successes"], r["episodes"])
            lines.append(f"| {name} | {100 * r['successes'] / r['episodes']:.0f} % | {100 * low:.0f}–{100 * high:.0f} % "
                         f"| {r['successes']} / {r['episodes']} |")
        (self.out / "results.md").write_text("\n".join(lines) + "\n")
        return results


def success_summary(results: dict[str, dict]) -> str:
    """``"; success base 4 % (2/50), Imagine-RL 10 % (5/50)"`` (empty without results)."""
    if not results:
        return ""
    return "; success " + ", ".join(f"{name} {100 * r['successes'] / r['episodes']:.0f} % "
                                    f"({r['successes']}/{r['episodes']})" for name, r in results.items())


def plot_rounds(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rounds = [row["round"] for row in rows]
    fig, (success, value, entropy, noise) = plt.subplots(1, 4, figsize=(16, 3.4))
    success.plot(rounds, [100 * row["success_rate"] for row in rows], "o-")
    success.set(xlabel="round (0: warm-up, base alone)", ylabel="success of collected episodes (%)", ylim=(-5, 105))
    value.plot(rounds, [row["q_executed"] for row in rows], "o-", label="Q of the executed chunks")
    value.plot(rounds, [row["realized_return"] for row in rows], "s--", label="their realized return")
    value.set(xlabel="round", ylabel="per query, round's episodes")
    value.legend(fontsize=8)
    entropy.plot(rounds, [row["entropy"] for row in rows], "o-", color="tab:green")
    entropy.set(xlabel="round", ylabel="actor entropy (nats)")
    temperature = entropy.twinx()
    temperature.plot(rounds, [row["temperature"] for row in rows], "s--", color="tab:red")
    temperature.set_ylabel("temperature α", color="tab:red")
    noise.plot(rounds, [row["noise_norm"] for row in rows], "o-", color="tab:purple")
    noise.set(xlabel="round", ylabel="mean ‖w‖ of the round's latents")
    for ax in (success, value, entropy, noise):
        ax.set_xticks(rounds)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
