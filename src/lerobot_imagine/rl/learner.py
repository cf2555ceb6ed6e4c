"""The fast learner: Algorithm 1's gradient steps in one process, over tables of what the
frozen models say about the replay buffer, so that a step runs no frozen model at all.

::

    replay buffer (transitions) ──extend()──▶ TransitionTable, one row per VLA query:
        φ(o_t), φ(o_{t+n})          the base's observation features, encoded once
        ā_t, R_t, done, γ^{n·H_q}   n-step return over the episode's next queries
        wm.*, next.wm.*             the world-model inputs (Imagine-RL only), with what the
                                    critic reads of them alone: confidence α, ρ and g^m
        w̃ ~ N(0, I), ã = π0(o, w̃)   K fresh candidates per row for the distillation (Eq. 4),
                                    decoded once with the shared prefix [+ X^fut(ã)]; w̃ is
                                    drawn from the run's seed and the row alone
        ā' = π0(o', w'), w' ~ π_θ   the target's chunk (Eq. 3), re-decoded with the current
                                    actor every ``refresh_every`` steps [+ X^fut(ā')]
    step: rows ~ U(table), one of the K candidates each ──▶ ImagineRLPolicy.forward
          ──▶ Adam over the policy's parameter groups ──▶ Polyak (policy.update)

The losses are the policy's own (:meth:`ImagineRLPolicy.losses`); only where ā' comes from
differs from ``lerobot-train``: a recent actor's decode instead of the current one's, the
way a target network lags.  Checkpoints are LeRobot's (``save_checkpoint``), so
``lerobot-eval --policy.path`` and ``lerobot-train --resume`` take them as they are; they
also keep the state of the generator that draws the batches, so a learner rebuilt from a
checkpoint (its table filled again from the buffer) takes the steps an unstopped one would.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
from lerobot.utils.constants import ACTION
from torch import Tensor
from tqdm import tqdm

from lerobot_imagine.dataset_keys import (
    DISCOUNT,
    DONE,
    NEXT_OBSERVATION_PREFIX,
    NEXT_PREFIX,
    REWARD,
    current_observation_key,
    next_observation_key,
)
from lerobot_imagine.lerobot_runs import PHASE_METRICS, checkpoint_of, publish_checkpoint
from lerobot_imagine.policies.imagine_rl.features import WorldModelHistory
from lerobot_imagine.policies.imagine_rl.modeling_imagine_rl import CANDIDATES, ImagineRLPolicy
from lerobot_imagine.policies.imagine_rl.networks import BASE_FEATURES
from lerobot_imagine.policies.imagine_rl.processor_imagine_rl import make_imagine_rl_pre_post_processors

#: What a checkpoint of the fast learner records of the phase that ended in it.
#: The state of the generator that draws the learner's batches, in a checkpoint's training state.
BATCH_GENERATOR_STATE = "batch_generator_state.safetensors"
#: Rows of the table a run's seed can number, apart from the next seed's.
ROWS_PER_SEED = 2**32


@dataclass
class LearnerConfig:
    """candidates: K fresh (w̃, ã) per row for the distillation.  refresh_every: gradient
    steps between re-decodes of ā' with the current actor.  n_step: queries summed into
    each return (1 is the paper's one-step target).  decode_batch: observations per
    frozen-model call when filling the table.  threads: torch's CPU threads in the learning
    process (small networks step fastest on one, and do not slow down when other work
    shares the cores; 0 keeps torch's default)."""

    candidates: int = 4
    refresh_every: int = 500
    n_step: int = 3
    decode_batch: int = 64
    threads: int = 1

    def __post_init__(self):
        for name in ("candidates", "refresh_every", "n_step", "decode_batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"learner.{name} must be at least 1, got {getattr(self, name)}.")


@dataclass
class Transition:
    """One VLA query as the table takes it: o_t and o_{t+1} as observation batches of one
    (cameras (1, 3, H, W) in [0, 1], ``observation.state``; ``task``), the executed chunk,
    the query's reward, whether it ended in an absorbing state, and its episode."""

    observation: dict
    next_observation: dict
    chunk: Tensor
    reward: float
    done: bool
    episode: int
    world_model_inputs: dict[str, Tensor] | None = None


def n_step_targets(rewards: Tensor, done: Tensor, episode: Tensor, n: int, discount: float
                   ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per row t (rows of an episode consecutive, in order): R_t = Σ_{i<m} γ^i r_{t+i},
    the row whose o' the target bootstraps from (t + m − 1), whether that row is absorbing,
    and γ^m, with m = min(n, rows up to and including the first absorbing one, rows left in
    the episode)."""
    rows = len(rewards)
    returns, last = rewards.clone(), torch.arange(rows)
    powers = torch.full((rows,), discount)
    for t in range(rows):
        total, factor, j = 0.0, 1.0, t
        for i in range(n):
            j = t + i
            total += factor * float(rewards[j])
            factor *= discount
            if done[j] or j + 1 >= rows or episode[j + 1] != episode[t]:
                break
        returns[t], last[t], powers[t] = total, j, factor
    return returns, last, done[last].clone(), powers


class TransitionTable:
    """The rows the learner samples (see the module docstring), grown episode by episode."""

    def __init__(self, policy: ImagineRLPolicy, cfg: LearnerConfig, seed: int = 0):
        self.policy, self.cfg, self.seed = policy, cfg, seed
        self.transitions: list[Transition] = []
        self.columns: dict[str, Tensor] = {}
        self._features: list[Tensor] = []
        self._next_features: list[Tensor] = []
        self._fresh: dict[str, list[Tensor]] = {}

    def __len__(self) -> int:
        return len(self.transitions)

    @torch.no_grad()
    def extend(self, transitions: list[Transition]) -> None:
        """Add whole episodes: encode their observations, decode their fresh candidates, and
        recompute the n-step columns (the next-chunk candidates follow at ``refresh``)."""
        if not transitions:
            return
        for start in range(0, len(transitions), self.cfg.decode_batch):
            part = transitions[start:start + self.cfg.decode_batch]
            observation, following = _stack([t.observation for t in part]), _stack([t.next_observation for t in part])
            self._features.append(self.policy.base.observation_features(observation))
            self._next_features.append(self.policy.base.observation_features(following))
            first_row = len(self.transitions) + start
            for key, value in self._fresh_candidates(observation, part, first_row).items():
                self._fresh.setdefault(key, []).append(value)
        self.transitions += transitions
        self._build_columns()

    def _fresh_candidates(self, observation: dict, part: list[Transition], first_row: int) -> dict[str, Tensor]:
        """K fresh latents w̃ ~ N(0, I) per row, their chunks (one shared prefix per row) and,
        with the world model, their imagined futures.  Row r's latents come from a generator
        of its own (the seed's r-th), so they do not depend on how the table was filled."""
        policy, k = self.policy, self.cfg.candidates
        fresh = torch.stack([
            torch.randn(k, *policy.noise_param.latent_shape,
                        generator=torch.Generator().manual_seed(self.seed * ROWS_PER_SEED + first_row + i))
            for i in range(len(part))])
        chunks = policy.decode(observation, fresh)
        out = {"fresh_noise": fresh, "fresh_chunks": chunks}
        if policy.config.use_world_model:
            inputs = _stack_inputs([t.world_model_inputs for t in part])
            memory = policy._memory({key: value.repeat_interleave(k, 0) for key, value in inputs.items()})
            out["fresh_future"] = policy.features.imagine(memory, chunks.flatten(0, 1)).unflatten(0, (len(part), k))
        return out

    def _build_columns(self) -> None:
        t = self.transitions
        rewards = torch.tensor([x.reward for x in t], dtype=torch.float32)
        done = torch.tensor([x.done for x in t])
        episode = torch.tensor([x.episode for x in t])
        returns, last, last_done, powers = n_step_targets(rewards, done, episode, self.cfg.n_step,
                                                          self.policy.config.chunk_discount)
        next_features = torch.cat(self._next_features)
        self.last = last
        self.columns = {
            BASE_FEATURES: torch.cat(self._features), next_observation_key(BASE_FEATURES): next_features[last],
            ACTION: torch.stack([x.chunk for x in t]), REWARD: returns, DONE: last_done.float(), DISCOUNT: powers,
            **{CANDIDATES + key: torch.cat(values) for key, values in self._fresh.items()},
        }
        if self.policy.config.use_world_model:
            inputs = _stack_inputs([x.world_model_inputs for x in t])
            self.columns.update({k: v for k, v in inputs.items() if not k.startswith(NEXT_PREFIX)})
            self.columns.update({k: v[last] for k, v in inputs.items() if k.startswith(NEXT_PREFIX)})
            # What the critic reads of o's and o''s memories alone (confidence, g^m), once per row.
            for prefix in ("", NEXT_PREFIX):
                remembered = self.policy.features.remembered_columns(WorldModelHistory.from_batch(self.columns, prefix))
                self.columns.update({prefix + k: v for k, v in remembered.items()})

    @torch.no_grad()
    def refresh(self) -> None:
        """ā' = π0(o', w'), w' ~ π_θ(o') for every row with the current actor [+ X^fut(ā')]."""
        policy, chunks, futures = self.policy, [], []
        following = self.columns[next_observation_key(BASE_FEATURES)]
        for start in range(0, len(self), self.cfg.decode_batch):
            rows = self.last[start:start + self.cfg.decode_batch]
            latent, _ = policy.actor({BASE_FEATURES: following[start:start + len(rows)]})
            observation = _stack([self.transitions[int(r)].next_observation for r in rows])
            part = policy.decode(observation, latent)
            chunks.append(part)
            if policy.config.use_world_model:
                memory = policy._memory({k: v[start:start + len(rows)] for k, v in self.columns.items()}, NEXT_PREFIX)
                futures.append(policy.features.imagine(memory, part))
        self.columns[CANDIDATES + "next_chunks"] = torch.cat(chunks)
        if futures:
            self.columns[CANDIDATES + "next_future"] = torch.cat(futures)

    def realized_returns(self) -> Tensor:
        """Σ_i γ^{i·H_q} r_{t+i} to the end of each row's episode (no bootstrap after a time-out)."""
        returns, following, gamma = torch.zeros(len(self)), 0.0, self.policy.config.chunk_discount
        for t in reversed(range(len(self))):
            ends = t + 1 == len(self) or self.transitions[t + 1].episode != self.transitions[t].episode
            following = self.transitions[t].reward + (0.0 if ends else gamma * following)
            returns[t] = following
        return returns

    @torch.no_grad()
    def executed_values(self, rows: list[int]) -> Tensor:
        """Q̄_a(o_t, ā_t; h_t) of the executed chunks of ``rows`` (ensemble mean)."""
        index = torch.as_tensor(rows, dtype=torch.long)
        return self.policy.executed_chunk_value({key: column[index] for key, column in self.columns.items()
                                                 if not key.startswith(CANDIDATES)})

    def sample(self, batch_size: int, generator: torch.Generator) -> dict[str, Tensor]:
        rows = torch.randint(len(self), (batch_size,), generator=generator)
        pick = torch.randint(self.cfg.candidates, (batch_size,), generator=generator)
        batch = {}
        for key, column in self.columns.items():
            value = column[rows]
            if key.startswith(CANDIDATES + "fresh"):
                value = value[torch.arange(batch_size), pick]
            batch[key] = value
        return batch


def _stack(observations: list[dict]) -> dict:
    """Observation batches of one → one batch (tensors concatenated, ``task`` lists joined)."""
    out = {}
    for key, value in observations[0].items():
        out[key] = [v for o in observations for v in o[key]] if key == "task" else torch.cat([o[key] for o in observations])
    return out


def _stack_inputs(inputs: list[dict[str, Tensor]]) -> dict[str, Tensor]:
    return {key: torch.stack([row[key] for row in inputs]) for key in inputs[0]}


def make_optimizer(policy: ImagineRLPolicy) -> torch.optim.Adam:
    """Adam over the policy's parameter groups, fused into one kernel: the per-tensor loop of
    the default implementation costs about a sixth of a step at these sizes on the CPU."""
    return torch.optim.Adam(policy.get_optim_params(), fused=True)


class FastLearner:
    """Gradient steps of Algorithm 1 over a :class:`TransitionTable` (see the module docstring)."""

    def __init__(self, policy: ImagineRLPolicy, cfg: LearnerConfig, batch_size: int = 256, seed: int = 0):
        self.policy, self.cfg, self.batch_size = policy.train(), cfg, batch_size
        self.table = TransitionTable(policy, cfg, seed)
        self.optimizer = make_optimizer(policy)
        self.steps = 0
        self.generator = torch.Generator().manual_seed(seed)

    def train(self, steps: int, desc: str = "gradient steps") -> dict[str, float]:
        """``steps`` more gradient steps; the mean of every logged value over them."""
        if len(self.table) == 0:
            raise ValueError("The learner's table is empty: add transitions before training.")
        sums: dict[str, float] = {}
        bar = tqdm(range(steps), desc=desc, unit="step", leave=False, disable=steps == 0)
        for i in bar:
            if self.steps % self.cfg.refresh_every == 0 or CANDIDATES + "next_chunks" not in self.table.columns:
                self.table.refresh()
            loss, logs = self.policy.forward(self.table.sample(self.batch_size, self.generator))
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            self.policy.update()
            self.steps += 1
            for key, value in logs.items():
                sums[key] = sums.get(key, 0.0) + value
            if i % 50 == 0:
                bar.set_postfix(q=f"{logs['q_action_mean']:.2f}", alpha=f"{logs['temperature']:.3f}")
        return {key: value / max(steps, 1) for key, value in sums.items()}

    # ---- checkpoints ------------------------------------------------------------------------
    def save(self, run_dir: Path, train_config, metrics: dict[str, float]) -> Path:
        """A LeRobot checkpoint ``<run_dir>/checkpoints/<step>/`` (weights, processors, train
        config, optimizer and RNG state, and the phase's mean ``metrics`` in
        ``training_state/phase_metrics.json``) and the ``last`` link to it, written atomically: a
        kill, full disk or power cut leaves the previous checkpoints and ``last`` as they were
        (at worst a ``.<step>.partial`` folder, replaced by the next save)."""
        from lerobot.common.train_utils import save_checkpoint, update_last_checkpoint
        from safetensors.torch import save_file

        checkpoint_dir = checkpoint_of(run_dir, self.steps)
        preprocessor, postprocessor = make_imagine_rl_pre_post_processors(self.policy.config)
        def write(partial: Path) -> None:
            save_checkpoint(partial, self.steps, train_config, self.policy, self.optimizer, None, preprocessor,
                            postprocessor, batch_size=self.batch_size)
            (partial / "training_state" / PHASE_METRICS).write_text(json.dumps(metrics, indent=2))
            save_file({"state": self.generator.get_state()}, str(partial / "training_state" / BATCH_GENERATOR_STATE))

        publish_checkpoint(checkpoint_dir, write)
        update_last_checkpoint(checkpoint_dir)
        return checkpoint_dir

    def load(self, checkpoint_dir: Path) -> None:
        """Continue from a checkpoint :meth:`save` wrote (weights, optimizer, step, RNG, the
        batch generator's state)."""
        from lerobot.common.train_utils import load_training_state
        from safetensors.torch import load_file

        checkpoint_dir = Path(checkpoint_dir)
        self.policy.load_state_dict(load_file(str(checkpoint_dir / "pretrained_model" / "model.safetensors")))
        self.steps, self.optimizer, _ = load_training_state(checkpoint_dir, self.optimizer, None)
        generator_state = checkpoint_dir / "training_state" / BATCH_GENERATOR_STATE
        if generator_state.is_file():  # checkpoints made before it was kept go on from the seed's batches
            self.generator.set_state(load_file(str(generator_state))["state"])


def episode_transitions(episode, episode_index: int, task: str) -> list[Transition]:
    """The table rows of a :class:`~lerobot_imagine.rl.collect.CollectedEpisode` (o_{t+1} of
    the last query is the episode's final observation)."""
    from .collect import env_observation_to_batch

    rows, queries = [], episode.queries
    for i, query in enumerate(queries):
        following = (episode.frames[queries[i + 1]["frame_index"]]["observation"] if i + 1 < len(queries)
                     else episode.final_observation)
        rows.append(Transition(env_observation_to_batch(episode.frames[query["frame_index"]]["observation"], task),
                               env_observation_to_batch(following, task), query["chunk"], query["reward"],
                               query["terminal"], episode_index))
    return rows


def buffer_transitions(root: Path, start: int, world_model_inputs: Path | None = None,
                       repo_prefix: str = "local/buffer") -> list[Transition]:
    """The replay buffer's transitions from row ``start`` on, as table rows (with their
    prepared world-model inputs, by transition ``index``, when given)."""
    from lerobot.datasets import LeRobotDataset
    from safetensors.torch import load_file

    dataset = LeRobotDataset(f"{repo_prefix}_transitions", root=Path(root) / "transitions")
    inputs, order = None, None
    if world_model_inputs is not None:
        inputs = {k: v for k, v in load_file(str(world_model_inputs)).items()}
        order = {int(index): row for row, index in enumerate(inputs.pop("index"))}
    rows = []
    for i in tqdm(range(start, dataset.num_frames), desc="buffer rows", unit="row", leave=False):
        item = dataset[i]
        observation = {k: v[None] for k, v in item.items()
                       if k.startswith("observation.") and not k.startswith(NEXT_OBSERVATION_PREFIX)}
        following = {current_observation_key(k): v[None] for k, v in item.items()
                     if k.startswith(NEXT_OBSERVATION_PREFIX)}
        task = {"task": [item["task"]]}
        own = None
        if inputs is not None:
            index = int(item["index"])
            if index not in order:
                raise KeyError(f"Transition {index} is not in {world_model_inputs}; prepare the buffer again.")
            own = {k: v[order[index]] for k, v in inputs.items()}
        rows.append(Transition({**observation, **task}, {**following, **task}, item["action"].float(),
                               float(item[REWARD].reshape(-1)[0]), bool(item[DONE].reshape(-1)[0]),
                               int(item["episode_index"]), own))
    return rows
