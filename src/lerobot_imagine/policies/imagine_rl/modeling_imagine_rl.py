"""Imagine-RL: noise-space SAC over a frozen base, with a world-model-augmented critic.

::

     o_t ──▶ π_θ (noise actor, Eq. 2) ──▶ w ──noise param.──▶ ε ──▶ frozen base π0 ──▶ ā (Eq. 1)
                                                                             │ first H_q executed
     frozen VTLWM ◀── history of x = [z, τ̂] (per-frame latents), ā ─────────┘
        │ X^fut(ā), X^hist, P^prev                                       (Φ_ψ, Eq. 8)
        ▼
     q = f_q(o, ā) (Eq. 9) ──▶ confidence-guided cross-attention per modality (Eqs. 10-11) ──▶ c^z, c^τ, g^z, g^τ
                     └───────────────────────────── [ζ, h] ──▶ 10 MLP heads ──▶ Q_a   (Eq. 12)
     Q_w(o, w̃) ◀── distilled from Q_a(o, π0(o, w̃))  (Eq. 4);   π_θ maximizes Q_w − α log π

``forward(batch)`` is one step of Algorithm 1 and returns the sum of four losses, each
reaching only its own parameters: the action-critic TD loss (targets under no_grad), the
noise-critic distillation (its target under no_grad), the actor loss (through the noise
critic with detached parameters) and the temperature loss.  ``update()`` moves the target
critic (Polyak).  With ``use_world_model=false`` (DSRL) no world-model input is read.

What a step reads may come precomputed with the batch, so that a gradient step runs no
frozen model at all (``lerobot_imagine.rl.learner``):

- ``observation.base_features`` / ``observation.next.base_features``: φ(o), φ(o') (else the
  base computes them from the batch's images with ``observation_encoder=base_features``);
- ``candidates.fresh_noise`` / ``candidates.fresh_chunks`` [/ ``candidates.fresh_future``]:
  w̃ ~ N(0, I), ã = π0(o, w̃) [and its X^fut] for the distillation (Eq. 4);
- ``candidates.next_chunks`` [/ ``candidates.next_future``]: ā' = π0(o', w'), w' ~ π_θ(o'),
  for the target (Eq. 3), decoded with a recent actor (else decoded now with this one).
"""

from __future__ import annotations

import copy
import math
import os
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import torch
from lerobot.configs import PreTrainedConfig
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import OBS_STATE
from safetensors import safe_open
from safetensors.torch import load_file
from torch import Tensor, nn
from torch.func import functional_call

from lerobot_imagine.dataset_keys import DISCOUNT, DONE, NEXT_PREFIX, REWARD, WM_EXECUTED_FUTURE, WM_HISTORY
from lerobot_imagine.frozen_bases import load_frozen_base, make_noise_parameterization, resolve_pretrained_path
from lerobot_imagine.policies.vtlwm import VTLWMPolicy

from .acting_history import ActingHistory
from .confidence import ResidualConfidence
from .configuration_imagine_rl import ImagineRLConfig, next_observation_key
from .features import ModalityMemory, WorldModelFeatures, WorldModelHistory
from .networks import BASE_FEATURES, ActionCritic, FeatureEncoder, NoiseActor, NoiseCritic, ObservationEncoder

#: Prefix of a batch's precomputed candidate chunks (see the module docstring).
CANDIDATES = "candidates."
#: Config fields naming the frozen collaborators: a saved checkpoint holds local folders
#: relative to itself (hub ids as they are), so it keeps working after the run is moved.
PORTABLE_PATHS = ("base_policy_path", "world_model_path")


def _relative_to(path: str | None, directory: Path) -> str | None:
    """A local folder as a path relative to ``directory``; hub ids and None unchanged."""
    if path is None or not Path(path).exists():
        return path
    return os.path.relpath(Path(path).resolve(), directory.resolve())


def _resolved_from(path: str | None, directory: Path) -> str | None:
    """The inverse of :func:`_relative_to` for a checkpoint in ``directory``."""
    if path is None or Path(path).is_absolute() or not (directory / path).exists():
        return path
    return str((directory / path).resolve())


@dataclass
class StepInputs:
    """What one step of Algorithm 1 reads, gathered once: the batch on the policy's device
    (with φ(o) and the world-model inputs), o, the world model's memory of the episode and
    what the critic reads of it, and the chunks decoded for the step with their futures."""

    batch: dict[str, Tensor]
    observation: dict[str, Tensor]
    memory: WorldModelHistory | None
    remembered: dict[str, ModalityMemory] | None
    candidates: dict[str, Tensor | None]


def standard_normal_log_density(latent: Tensor) -> Tensor:
    """log N(w; 0, I) per row of latents (N, ...): the base's own noise distribution."""
    flat = latent.flatten(1)
    return -0.5 * (flat.pow(2).sum(-1) + flat.shape[1] * math.log(2 * math.pi))


class ImagineRLPolicy(PreTrainedPolicy):
    config_class = ImagineRLConfig
    name = "imagine_rl"

    def __init__(self, config: ImagineRLConfig, dataset_stats: dict | None = None, base=None, world_model=None,
                 **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        c = config
        self.noise_param = make_noise_parameterization(c.noise_parameterization, c.chunk_size, c.action_dim, c.noise_knots,
                                                 c.noise_modes)
        # Frozen collaborators: not submodules, so never in the state dict or the optimizer.
        # Given ones are attached now; ones named by path are loaded when first used, so
        # acting never loads the world model.
        self._frozen: dict = {}
        if base is not None or (c.base_policy_path and c.observation_encoder == "base_features"
                                and c.base_feature_dim is None):
            self.attach_base(base)
        if c.observation_encoder == "base_features" and c.base_feature_dim is None:
            raise ValueError("observation_encoder=base_features needs the base's feature size: attach a base "
                             "(--policy.base_policy_path) or set base_feature_dim.")

        def encoder() -> nn.Module:
            if c.observation_encoder == "base_features":
                return FeatureEncoder(c.base_feature_dim, c.feature_dim)
            return ObservationEncoder(c.cameras, c.state_dim, c.feature_dim, c.image_size)

        # One attention per modality the critic reads (``world_model_modalities``), in the order z, τ.
        sizes = {"z": c.world_model_embed_dim, "tau": c.world_model_torque_dim}
        dims = {name: sizes[name] for name in c.critic_ablation.modalities} if c.use_world_model else None
        self.action_critic = ActionCritic(
            encoder(), c.feature_dim, c.chunk_size * c.action_dim, c.action_dim, c.num_critics, c.attention_width,
            c.attention_heads, c.attention_head_dim, c.head_hidden, dims, c.world_model_history,
        )
        self.target_critic = copy.deepcopy(self.action_critic).requires_grad_(False)
        self.noise_critic = NoiseCritic(encoder(), c.feature_dim, self.noise_param.latent_dim, c.head_hidden)
        self.actor = NoiseActor(encoder(), c.feature_dim, self.noise_param.latent_shape, c.noise_bound, c.head_hidden)
        self.log_temperature = nn.Parameter(torch.tensor(float(c.initial_temperature)).log())
        if c.use_world_model and world_model is not None:
            self.attach_world_model(world_model)
        self.reset()

    # ---- saving and loading -------------------------------------------------------------------
    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        """The weights and a config whose base and world model are relative to the checkpoint
        (or hub ids), without the buffer's world-model inputs, which only training reads."""
        c = self.config
        kept = {name: getattr(c, name) for name in (*PORTABLE_PATHS, "world_model_inputs_path")}
        for name in PORTABLE_PATHS:
            setattr(c, name, _relative_to(kept[name], Path(save_directory)))
        c.world_model_inputs_path = None
        try:
            super()._save_pretrained(save_directory, state_dict)
        finally:
            for name, value in kept.items():
                setattr(c, name, value)

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | Path, *, config: PreTrainedConfig | None = None,
                        **kwargs) -> ImagineRLPolicy:
        """LeRobot's loading, with the base and world model found relative to a local checkpoint."""
        if config is None:
            hub = {k: kwargs[k] for k in ("force_download", "token", "cache_dir", "local_files_only", "revision")
                   if k in kwargs}
            config = PreTrainedConfig.from_pretrained(pretrained_name_or_path, **hub)
        directory = Path(pretrained_name_or_path)
        if directory.is_dir():
            for name in PORTABLE_PATHS:
                setattr(config, name, _resolved_from(getattr(config, name), directory))
        return super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)

    # ---- frozen collaborators ---------------------------------------------------------------
    def attach_base(self, base=None) -> None:
        if base is None:
            base = load_frozen_base(self.config.base_policy_path, device=self.config.device)
        if base.noise_shape != (self.config.chunk_size, self.config.action_dim):
            raise ValueError(f"The base decodes chunks of {base.noise_shape}; this policy was configured for "
                             f"({self.config.chunk_size}, {self.config.action_dim}) (chunk_size, action_dim).")
        if self.config.observation_encoder == "base_features":
            if self.config.base_feature_dim is None:
                self.config.base_feature_dim = base.feature_dim
            elif self.config.base_feature_dim != base.feature_dim:
                raise ValueError(f"The base's observation features have {base.feature_dim} values; this policy "
                                 f"was trained on {self.config.base_feature_dim} (base_feature_dim).")
        self._frozen["base"] = base

    def attach_world_model(self, world_model=None) -> None:
        if world_model is None:
            world_model = VTLWMPolicy.from_pretrained(resolve_pretrained_path(self.config.world_model_path))
        world_model.eval().requires_grad_(False)
        c, world_model_config = self.config, world_model.config
        found = (world_model_config.embed_dim, world_model_config.torque_dim, world_model_config.history,
                 world_model_config.horizon)
        wanted = (c.world_model_embed_dim, c.world_model_torque_dim, c.world_model_history, c.world_model_horizon)
        if found != wanted:
            raise ValueError(f"The world model has (embed_dim, torque_dim, history, horizon) = {found}; this policy "
                             f"was configured for {wanted} (world_model_embed_dim, world_model_torque_dim, "
                             f"world_model_history, world_model_horizon).")
        confidence = ResidualConfidence(c.confidence_beta, c.confidence_alpha_min, c.confidence_eps)
        self._frozen["features"] = WorldModelFeatures(world_model, c.world_model_horizon, confidence,
                                                      c.critic_ablation)

    @property
    def base(self):
        if "base" not in self._frozen:
            if not self.config.base_policy_path:
                raise RuntimeError("No base policy: set --policy.base_policy_path (or pass base=...).")
            self.attach_base()
        return self._frozen["base"]

    @property
    def features(self) -> WorldModelFeatures:
        if "features" not in self._frozen:
            if not (self.config.use_world_model and self.config.world_model_path):
                raise RuntimeError("No world model: set --policy.world_model_path, or use_world_model=false for DSRL.")
            self.attach_world_model()
        return self._frozen["features"]

    # ---- pieces of Algorithm 1 ------------------------------------------------------------
    def _observation(self, batch: dict, following: bool = False) -> dict[str, Tensor]:
        """What the critics and the actor read of o_t, or of o_{t+1} (``following``) in a
        buffer batch: the cameras and the state, or φ(o) (from the batch, else from the base)."""
        key = next_observation_key if following else (lambda k: k)
        if self.config.observation_encoder == "base_features":
            if key(BASE_FEATURES) in batch:
                return {BASE_FEATURES: batch[key(BASE_FEATURES)]}
            return {BASE_FEATURES: self.base.observation_features(self._base_observation(batch, key))}
        return {cam: batch[key(cam)] for cam in [*self.config.cameras, OBS_STATE]}

    def _with_observation_features(self, batch: dict) -> dict:
        """The batch with φ(o) and φ(o') (``observation_encoder=base_features``), computed by
        the base once when the batch does not carry them."""
        if self.config.observation_encoder != "base_features":
            return batch
        return {**batch, BASE_FEATURES: self._observation(batch)[BASE_FEATURES],
                next_observation_key(BASE_FEATURES): self._observation(batch, following=True)[BASE_FEATURES]}

    def _base_observation(self, batch: dict, key=lambda k: k) -> dict:
        """The observation batch the frozen base reads (o_t, or o_{t+1} with ``key``)."""
        observation = {}
        for name in [*self.config.cameras, OBS_STATE]:
            if key(name) not in batch:
                raise KeyError(f"The batch lacks {key(name)!r}; imagine_rl reads the cameras {self.config.cameras} "
                               f"and {OBS_STATE!r}; got {sorted(batch)}.")
            observation[name] = batch[key(name)]
        if "task" in batch:
            observation["task"] = batch["task"]
        return observation

    def decode(self, batch: dict, latent: Tensor, following: bool = False) -> Tensor:
        """ā = π0(o, ε(w)) (Eq. 1) with the frozen base, for o_t (or o_{t+1}) of ``batch``;
        latent (N, *latent_shape) or (N, K, *latent_shape), K sharing each prefix."""
        observation = self._base_observation(batch, next_observation_key if following else (lambda k: k))
        if latent.dim() == 1 + len(self.noise_param.latent_shape):
            return self.base.decode(observation, self.noise_param.to_chunk(latent))
        n, k = latent.shape[:2]
        noise = self.noise_param.to_chunk(latent.flatten(0, 1)).unflatten(0, (n, k))
        return self.base.decode(observation, noise)

    def q_values(self, critic: ActionCritic, observation: dict[str, Tensor], chunks: Tensor,
                 memory: WorldModelHistory | None, future: Tensor | None = None,
                 remembered: dict[str, ModalityMemory] | None = None, encoding: Tensor | None = None) -> Tensor:
        """Q_a of every ensemble member (members, N); Φ_ψ's world-model tokens when enabled
        (``future``: X^fut already imagined for these chunks, ``remembered``: what the tokens
        take from ``memory`` alone, already computed); ``encoding``: the critic's encoder output
        of ``observation`` when already computed."""
        tokens = self.features.tokens(memory, chunks, future, remembered) if self.config.use_world_model else None
        return critic(observation, chunks, tokens, encoding)

    def _memory(self, batch: dict, prefix: str = "") -> WorldModelHistory | None:
        return WorldModelHistory.from_batch(batch, prefix) if self.config.use_world_model else None

    def _with_world_model_inputs(self, batch: dict) -> dict:
        """The batch with its ``wm.*`` / ``next.wm.*`` inputs, from the prepared file when the
        batch does not carry them (looked up once per step)."""
        if self.config.use_world_model and WM_HISTORY not in batch and self.config.world_model_inputs_path:
            return {**batch, **self._stored_world_model_inputs(batch["index"])}
        return batch

    def _stored_world_model_inputs(self, index: Tensor) -> dict[str, Tensor]:
        """Rows of the buffer's precomputed world-model inputs for the transitions ``index``."""
        if "inputs" not in self._frozen:
            path = self.config.world_model_inputs_path
            with safe_open(path, "pt") as stored:
                made_with = (stored.metadata() or {}).get("horizon")
            if made_with is not None and int(made_with) != self.config.world_model_horizon:
                raise ValueError(f"{path} was made with the world model's H_f = {made_with}; this critic reads "
                                 f"H_f = {self.config.world_model_horizon} (world_model_horizon): run "
                                 f"`lerobot-imagine prepare-buffer` with the critic's world model.")
            table = load_file(path)
            # What the critic reads of each row's memories alone, once (older files lack it).
            for prefix in ("", NEXT_PREFIX):
                remembered = self.features.remembered_columns(WorldModelHistory.from_batch(table, prefix))
                table.update({prefix + k: v for k, v in remembered.items()})
            order = torch.full((int(table["index"].max()) + 1,), -1, dtype=torch.long)
            order[table["index"]] = torch.arange(len(table["index"]))
            self._frozen["inputs"] = (table, order)
        table, order = self._frozen["inputs"]
        index = index.reshape(-1).cpu().long()
        if (index >= len(order)).any():
            raise KeyError(f"Transitions {index[index >= len(order)].tolist()} are not in "
                           f"{self.config.world_model_inputs_path} (it covers transitions up to {len(order) - 1}): the "
                           f"buffer grew since it was made; run `lerobot-imagine prepare-buffer` again.")
        rows = order[index]
        if (rows < 0).any():
            raise KeyError(f"Transitions {index.reshape(-1)[rows < 0].tolist()} are not in "
                           f"{self.config.world_model_inputs_path}; run `lerobot-imagine prepare-buffer` again.")
        return {k: v[rows].to(index.device) for k, v in table.items() if k != "index"}

    @property
    def temperature(self) -> Tensor:
        return self.log_temperature.exp()

    @torch.no_grad()
    def td_target(self, batch: dict[str, Tensor], next_chunks: Tensor | None = None,
                  next_future: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Eq. 3: y = r + γ^{H_q} (1 − done) · mean_i Q̄_i(o', ā'; h'), ā' = π0(o', w'),
        w' ~ π_θ(o') (``next_chunks``: ā' already decoded, ``next_future``: its X^fut).
        γ^{H_q} is the batch's ``next.discount`` when it carries one (n-step returns).
        Returns y (N,) and the members' Q̄_i (members, N)."""
        batch = self._with_world_model_inputs(batch)
        following = self._observation(batch, following=True)
        if next_chunks is None:
            next_latent, _ = self.actor(following)
            next_chunks = self.decode(batch, next_latent, following=True)
        members = self.q_values(self.target_critic, following, next_chunks, self._memory(batch, NEXT_PREFIX), next_future)
        not_terminal = 1.0 - batch[DONE].float().reshape(-1)
        reward = batch[REWARD].float().reshape(-1)
        discount = batch[DISCOUNT].float().reshape(-1) if DISCOUNT in batch else self.config.chunk_discount
        return reward + discount * not_terminal * members.mean(0), members

    @torch.no_grad()
    def candidate_chunks(self, batch: dict[str, Tensor]) -> dict[str, Tensor | None]:
        """The chunks one step decodes with the frozen base, and what the VTLWM imagines for
        them (both rollouts in one batched call): ā' = π0(o', w'), w' ~ π_θ(o') for the
        target (Eq. 3), and ã = π0(o, w̃), w̃ ~ N(0, I) for the distillation (Eq. 4).
        Candidates the batch carries (``candidates.*``) are taken as they are."""
        stored = {key.removeprefix(CANDIDATES): value for key, value in batch.items() if key.startswith(CANDIDATES)}
        out = {"next_chunks": stored.get("next_chunks"), "next_future": stored.get("next_future"),
               "fresh": stored.get("fresh_noise"), "fresh_chunks": stored.get("fresh_chunks"),
               "fresh_future": stored.get("fresh_future")}
        if out["next_chunks"] is None:
            next_latent, _ = self.actor(self._observation(batch, following=True))
            out["next_chunks"], out["next_future"] = self.decode(batch, next_latent, following=True), None
        if out["fresh_chunks"] is None:
            action = batch["action"]
            out["fresh"] = torch.randn(action.shape[0], *self.noise_param.latent_shape, device=action.device)
            out["fresh_chunks"], out["fresh_future"] = self.decode(batch, out["fresh"]), None
        if self.config.use_world_model:
            pending = [(name, prefix) for name, prefix in (("next", NEXT_PREFIX), ("fresh", ""))
                       if out[f"{name}_future"] is None]
            if pending:
                futures = self.features.imagine_together(
                    [(self._memory(batch, prefix), out[f"{name}_chunks"]) for name, prefix in pending])
                for (name, _), future in zip(pending, futures, strict=True):
                    out[f"{name}_future"] = future
        return out

    def losses(self, batch: dict[str, Tensor]) -> tuple[dict[str, Tensor], dict[str, float]]:
        """The four losses of one step of Algorithm 1, in its order, and what to log.

        The chunks the step decodes with the frozen base (ā' for the target, ã for the
        distillation) and their imagined futures are made first, in one batched call
        (``candidate_chunks``): an optimisation of the order, not a change to it, since
        nothing they depend on is updated within the step."""
        step = self._step_inputs(batch)
        action_critic_loss, action_logs, action_encoding = self.compute_loss_action_critic(step)
        noise_critic_loss, noise_encoding = self.compute_loss_noise_critic(step, action_encoding)
        actor_loss, log_prob, actor_logs = self.compute_loss_actor(step, noise_encoding)
        temperature_loss = self.compute_loss_temperature(log_prob)
        losses = {"action_critic_loss": action_critic_loss, "noise_critic_loss": noise_critic_loss,
                  "actor_loss": actor_loss, "temperature_loss": temperature_loss}
        return losses, {**{name: loss.item() for name, loss in losses.items()},
                        "temperature": self.temperature.item(), **action_logs, **actor_logs}

    def _step_inputs(self, batch: dict[str, Tensor]) -> StepInputs:
        device = self.log_temperature.device
        batch = {k: v.to(device) if isinstance(v, Tensor) else v for k, v in batch.items()}
        batch = self._with_observation_features(self._with_world_model_inputs(batch))
        memory = self._memory(batch)
        # What the critic reads of the world model's memory alone is shared by the TD term
        # and the distillation target.
        remembered = None if memory is None else self.features.remember(memory)
        return StepInputs(batch, self._observation(batch), memory, remembered, self.candidate_chunks(batch))

    def compute_loss_action_critic(self, step: StepInputs) -> tuple[Tensor, dict[str, float], Tensor]:
        """Eq. 3: every member of the ensemble toward y = r + γ^{H_q} mean_i Q̄_i(o', ā'; h').
        Like the paper, and unlike SAC's soft target, y has no entropy term.  Also returns
        the critic's encoding of o, which the distillation target reuses."""
        td_target, _ = self.td_target(step.batch, step.candidates["next_chunks"], step.candidates["next_future"])
        executed_future = None if step.memory is None else step.memory.executed_future
        encoding = self.action_critic.encoder(step.observation)
        q = self.q_values(self.action_critic, step.observation, step.batch["action"], step.memory, executed_future,
                          step.remembered, encoding)
        loss = (q - td_target).pow(2).mean()
        return loss, {"q_action_mean": q.mean().item(), "q_target_mean": td_target.mean().item()}, encoding

    def compute_loss_noise_critic(self, step: StepInputs, action_encoding: Tensor) -> tuple[Tensor, Tensor]:
        """Eq. 4: Q_w(o, w̃) ≈ Q_a(o, π0(o, w̃); h), w̃ ~ N(0, I), the target under no_grad.
        Also returns the noise critic's encoding of o, which the actor reads detached."""
        with torch.no_grad():
            target = self.q_values(self.action_critic, step.observation, step.candidates["fresh_chunks"],
                                   step.memory, step.candidates["fresh_future"], step.remembered,
                                   action_encoding.detach()).mean(0)
        encoding = self.noise_critic.encoder(step.observation)
        loss = (self.noise_critic(step.observation, step.candidates["fresh"], encoding) - target).pow(2).mean()
        return loss, encoding

    def compute_loss_actor(self, step: StepInputs, noise_encoding: Tensor) -> tuple[Tensor, Tensor, dict[str, float]]:
        """The noise actor maximizes Q_w(o, π_θ(o)) − α log π_θ, minus β KL(π_θ(·|o) ‖ N(0, I))
        with β = ``prior_weight`` (one-sample estimate).  The noise critic's parameters and its
        encoding of o are read detached, so this loss moves the actor only.  Returns log π_θ
        of the sampled latents for the temperature loss."""
        latent, log_prob = self.actor(step.observation)
        frozen_noise_critic = {k: v.detach() for k, v in self.noise_critic.named_parameters()}
        q_noise = functional_call(self.noise_critic, frozen_noise_critic, (step.observation, latent),
                                  {"encoding": noise_encoding.detach()})
        prior_kl = log_prob - standard_normal_log_density(latent)
        loss = (self.temperature.detach() * log_prob - q_noise + self.config.prior_weight * prior_kl).mean()
        return loss, log_prob, {"q_noise_mean": q_noise.mean().item(), "entropy": -log_prob.mean().item(),
                                "prior_kl": prior_kl.mean().item()}

    def compute_loss_temperature(self, log_prob: Tensor) -> Tensor:
        """SAC's temperature loss toward the target entropy, on log α (as SAC implementations
        do: α = exp(log α) stays positive)."""
        target_entropy = self.config.entropy_target(self.noise_param.latent_dim)
        return -(self.log_temperature * (log_prob.detach() + target_entropy)).mean()

    @torch.no_grad()
    def executed_chunk_value(self, batch: dict[str, Tensor]) -> Tensor:
        """Q̄_a(o_t, ā_t; h_t) (N,): the ensemble mean of the action critic for the chunks the
        batch's queries executed, with the world model's view of them when enabled (the
        ``wm.*`` inputs from the batch, else from ``world_model_inputs_path``)."""
        batch = self._with_world_model_inputs(batch)
        memory = self._memory(batch)
        future = None if memory is None else memory.executed_future
        return self.q_values(self.action_critic, self._observation(batch), batch["action"], memory, future).mean(0)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        losses, logs = self.losses(batch)
        return sum(losses.values()), logs

    def update(self) -> None:
        """Polyak-average the target critic toward the action critic."""
        with torch.no_grad():
            torch._foreach_lerp_(list(self.target_critic.parameters()), list(self.action_critic.parameters()),
                                 self.config.tau)

    def get_optim_params(self) -> list[dict]:
        c = self.config
        return [
            {"params": list(self.actor.parameters()), "lr": c.actor_lr},
            {"params": list(self.action_critic.encoder.parameters()) + list(self.noise_critic.encoder.parameters()),
             "lr": c.critic_encoder_lr},
            {"params": [p for n, p in self.action_critic.named_parameters() if not n.startswith("encoder.")]
             + [p for n, p in self.noise_critic.named_parameters() if not n.startswith("encoder.")]
             + [self.log_temperature], "lr": c.critic_lr},
        ]

    # ---- acting -----------------------------------------------------------------------------
    def reset(self) -> None:
        self._action_queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)
        if "acting_history" in self._frozen:
            self._frozen["acting_history"].reset()

    @property
    def ranks_with_world_model(self) -> bool:
        """Acting picks the best of K with the world-model critic, which reads the episode's frames."""
        return self.config.action_mode == "best_of_k" and self.config.use_world_model

    @property
    def acting_history(self) -> ActingHistory:
        """The VTLWM's latents of the running episodes' frames (loads the world model)."""
        if "acting_history" not in self._frozen:
            self._frozen["acting_history"] = ActingHistory(self.features.world_model, self.config.world_model_horizon)
        return self._frozen["acting_history"]

    @torch.no_grad()
    def sample_latent(self, batch: dict[str, Tensor], deterministic: bool | None = None) -> Tensor:
        """w ~ π_θ(·|o), or its tanh-bounded mean when ``deterministic`` (default: when the
        config's ``action_mode`` is ``mean``)."""
        deterministic = self.config.action_mode == "mean" if deterministic is None else deterministic
        return self.actor(self._observation(batch), deterministic=deterministic)[0]

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], deterministic: bool | None = None, **kwargs) -> Tensor:
        """The chunk the policy executes in its ``action_mode`` (``deterministic`` forces the
        actor's mean (true) or a sample (false))."""
        if deterministic is None and self.config.action_mode == "best_of_k":
            return self.best_of_k_chunk(batch)
        return self.decode(batch, self.sample_latent(batch, deterministic))

    @torch.no_grad()
    def best_of_k_chunk(self, batch: dict[str, Tensor]) -> Tensor:
        """K latents (actor samples, or N(0, I) with ``best_of_k_source=base``) decoded with
        the shared prefix; the chunk with the highest ensemble-mean Q_a (N, H_a, A)."""
        c = self.config
        observation = self._observation(batch)
        n = next(iter(observation.values())).shape[0]
        if c.best_of_k_source == "base":
            latents = torch.randn(n, c.best_of_k, *self.noise_param.latent_shape, device=self.log_temperature.device)
        else:
            repeated = {key: value.repeat_interleave(c.best_of_k, 0) for key, value in observation.items()}
            latents = self.actor(repeated)[0].unflatten(0, (n, c.best_of_k))
        chunks = self.decode(batch, latents)  # (N, K, H_a, A)
        repeated = {key: value.repeat_interleave(c.best_of_k, 0) for key, value in observation.items()}
        memory = future = None
        if c.use_world_model:
            history = self.acting_history
            if history.frames == len(history.actions):  # called outside select_action: this frame is new
                history.observe(batch)
            inputs = history.inputs(chunks)
            memory, future = WorldModelHistory.from_batch(inputs), inputs[WM_EXECUTED_FUTURE]
        values = self.q_values(self.action_critic, repeated, chunks.flatten(0, 1), memory, future).mean(0)
        best = values.view(n, c.best_of_k).argmax(1)
        return chunks[torch.arange(n), best]

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """The chunk of ``action_mode`` is decoded by the base; its first H_q actions are
        executed from a queue."""
        if self.ranks_with_world_model:
            self.acting_history.observe(batch)
        if not self._action_queue:
            chunk = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._action_queue.extend(chunk.transpose(0, 1))
        action = self._action_queue.popleft()
        if self.ranks_with_world_model:
            self.acting_history.executed(action)
        return action
