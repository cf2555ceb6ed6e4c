"""Imagine-RL: noise-space SAC over a frozen base, with a world-model-augmented critic.

::

     o_t ──▶ π_θ (noise actor) ──▶ w ──noise param.──▶ ε ──▶ frozen base π0 ──▶ ā (H_a × A)
                                                                             │ first H_q executed
     frozen VTLWM ◀── history of x = [z, τ̂] (per-frame latents), ā ─────────┘
        │ X^fut(ā), X^hist, P^prev                                       (Φ_ψ, Eq. 5)
        ▼
     ζ = f_q(o, ā) ──▶ confidence-guided cross-attention per modality (Eqs. 6-8) ──▶ c^z, c^τ, g^z, g^τ
                     └───────────────────────────── [ζ, h] ──▶ 10 MLP heads ──▶ Q_a   (Eq. 9)
     Q_w(o, w̃) ◀── distilled from Q_a(o, π0(o, w̃))  (Eq. 3);   π_θ maximizes Q_w − α log π

``forward(batch)`` is one step of Algorithm 1 and returns the sum of four losses, each
reaching only its own parameters: the action-critic TD loss (targets under no_grad), the
noise-critic distillation (its target under no_grad), the actor loss (through the noise
critic with detached parameters) and the temperature loss.  ``update()`` moves the target
critic (Polyak).  With ``use_world_model=false`` (DSRL) no world-model input is read.
"""

from __future__ import annotations

import copy
from collections import deque

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import OBS_STATE
from torch import Tensor, nn
from torch.func import functional_call

from lerobot_imagine.base_policies import make_noise_parameterization

from .configuration_imagine_rl import ImagineRLConfig, next_observation_key
from .confidence import ResidualConfidence
from .features import WorldModelFeatures, WorldModelHistory
from .networks import ActionCritic, NoiseActor, NoiseCritic, ObservationEncoder

#: Prefix of the world-model inputs of o_{t+1} (``next.wm.history``, ...).
NEXT = "next."


class ImagineRLPolicy(PreTrainedPolicy):
    config_class = ImagineRLConfig
    name = "imagine_rl"

    def __init__(self, config: ImagineRLConfig, dataset_stats: dict | None = None, base=None, world_model=None,
                 **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        c = config
        self.noise = make_noise_parameterization(c.noise_parameterization, c.chunk_size, c.action_dim, c.noise_knots)

        def encoder() -> ObservationEncoder:
            return ObservationEncoder(c.cameras, c.state_dim, c.feature_dim, c.image_size)

        dims = {"z": c.world_model_embed_dim, "tau": c.world_model_torque_dim} if c.use_world_model else None
        self.action_critic = ActionCritic(
            encoder(), c.feature_dim, c.chunk_size * c.action_dim, c.action_dim, c.num_critics, c.attention_width,
            c.attention_heads, c.attention_head_dim, c.head_hidden, dims, c.world_model_history,
        )
        self.target_critic = copy.deepcopy(self.action_critic).requires_grad_(False)
        self.noise_critic = NoiseCritic(encoder(), c.feature_dim, self.noise.latent_dim, c.head_hidden)
        self.actor = NoiseActor(encoder(), c.feature_dim, self.noise.latent_shape, c.noise_bound, c.head_hidden)
        self.log_temperature = nn.Parameter(torch.tensor(float(c.initial_temperature)).log())
        # Frozen collaborators: not submodules, so never in the state dict or the optimizer.
        self._frozen: dict = {}
        if base is not None or c.base_policy_path:
            self.attach_base(base)
        if c.use_world_model and (world_model is not None or c.world_model_path):
            self.attach_world_model(world_model)
        self.reset()

    # ---- frozen collaborators ---------------------------------------------------------------
    def attach_base(self, base=None) -> None:
        if base is None:
            from lerobot_imagine.base_policies import load_frozen_base

            base = load_frozen_base(self.config.base_policy_path, device=self.config.device)
        if base.noise_shape != (self.config.chunk_size, self.config.action_dim):
            raise ValueError(f"The base decodes chunks of {base.noise_shape}; this policy was configured for "
                             f"({self.config.chunk_size}, {self.config.action_dim}) (chunk_size, action_dim).")
        self._frozen["base"] = base

    def attach_world_model(self, world_model=None) -> None:
        if world_model is None:
            from lerobot_imagine.base_policies import resolve_pretrained_path
            from lerobot_imagine.policies.vtlwm import VTLWMPolicy

            world_model = VTLWMPolicy.from_pretrained(resolve_pretrained_path(self.config.world_model_path))
        world_model.eval().requires_grad_(False)
        c, w = self.config, world_model.config
        found = (w.embed_dim, world_model.config.torque_dim, w.history)
        wanted = (c.world_model_embed_dim, c.world_model_torque_dim, c.world_model_history)
        if found != wanted:
            raise ValueError(f"The world model has (embed_dim, torque_dim, history) = {found}; this policy was "
                             f"configured for {wanted}.")
        confidence = ResidualConfidence(c.confidence_beta, c.confidence_alpha_min, c.confidence_eps)
        self._frozen["features"] = WorldModelFeatures(world_model, c.world_model_horizon, confidence)

    @property
    def base(self):
        if "base" not in self._frozen:
            raise RuntimeError("No base policy: set --policy.base_policy_path (or pass base=...).")
        return self._frozen["base"]

    @property
    def features(self) -> WorldModelFeatures:
        if "features" not in self._frozen:
            raise RuntimeError("No world model: set --policy.world_model_path, or use_world_model=false for DSRL.")
        return self._frozen["features"]

    # ---- pieces of Algorithm 1 ------------------------------------------------------------
    def _observation(self, batch: dict, following: bool = False) -> tuple[dict[str, Tensor], Tensor]:
        """The cameras and state of o_t, or of o_{t+1} (``following``) in a buffer batch."""
        key = next_observation_key if following else (lambda k: k)
        return {cam: batch[key(cam)] for cam in self.config.cameras}, batch[key(OBS_STATE)]

    def decode(self, images: dict[str, Tensor], state: Tensor, latent: Tensor, task=None) -> Tensor:
        """ā = π0(o, ε(w)) (Eq. 1) with the frozen base."""
        observation = {**images, OBS_STATE: state}
        if task is not None:
            observation["task"] = task
        return self.base.decode(observation, self.noise.to_chunk(latent))

    def q_values(self, critic: ActionCritic, images, state, chunks, memory: WorldModelHistory | None,
                 future: Tensor | None = None) -> Tensor:
        """Q_a of every ensemble member (members, N); Φ_ψ's world-model tokens when enabled
        (``future``: X^fut already imagined for these chunks)."""
        tokens = self.features.tokens(memory, chunks, future) if self.config.use_world_model else None
        return critic(images, state, chunks, tokens)

    def _memory(self, batch: dict, prefix: str = "") -> WorldModelHistory | None:
        return WorldModelHistory.from_batch(batch, prefix) if self.config.use_world_model else None

    def _with_world_model_inputs(self, batch: dict) -> dict:
        """The batch with its ``wm.*`` / ``next.wm.*`` inputs, from the prepared file when the
        batch does not carry them (looked up once per step)."""
        if self.config.use_world_model and "wm.history" not in batch and self.config.world_model_inputs_path:
            return {**batch, **self._stored_world_model_inputs(batch["index"])}
        return batch

    def _stored_world_model_inputs(self, index: Tensor) -> dict[str, Tensor]:
        """Rows of the buffer's precomputed world-model inputs for the transitions ``index``."""
        if "inputs" not in self._frozen:
            from safetensors.torch import load_file

            table = load_file(self.config.world_model_inputs_path)
            order = torch.full((int(table["index"].max()) + 1,), -1, dtype=torch.long)
            order[table["index"]] = torch.arange(len(table["index"]))
            self._frozen["inputs"] = (table, order)
        table, order = self._frozen["inputs"]
        rows = order[index.reshape(-1).cpu().long()]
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
        """Eq. 2: y = r + γ^{H_q} (1 − done) · mean_i Q̄_i(o', ā'; h'), ā' = π0(o', w'),
        w' ~ π_θ(o') (``next_chunks``: ā' already decoded, ``next_future``: its X^fut).
        Returns y (N,) and the members' Q̄_i (members, N)."""
        batch = self._with_world_model_inputs(batch)
        next_images, next_state = self._observation(batch, following=True)
        if next_chunks is None:
            next_latent, _ = self.actor(next_images, next_state)
            next_chunks = self.decode(next_images, next_state, next_latent, batch.get("task"))
        members = self.q_values(self.target_critic, next_images, next_state, next_chunks, self._memory(batch, NEXT),
                                next_future)
        not_terminal = 1.0 - batch["next.done"].float().reshape(-1)
        reward = batch["next.reward"].float().reshape(-1)
        return reward + self.config.chunk_discount * not_terminal * members.mean(0), members

    @torch.no_grad()
    def candidate_chunks(self, batch: dict[str, Tensor]) -> dict[str, Tensor | None]:
        """The chunks one step decodes with the frozen base, and what the VTLWM imagines for
        them (both rollouts in one batched call): ā' = π0(o', w'), w' ~ π_θ(o') for the
        target (Eq. 2), and ã = π0(o, w̃), w̃ ~ N(0, I) for the distillation (Eq. 3)."""
        images, state = self._observation(batch)
        next_images, next_state = self._observation(batch, following=True)
        next_latent, _ = self.actor(next_images, next_state)
        fresh = torch.randn(state.shape[0], *self.noise.latent_shape, device=state.device)
        out = {"next_chunks": self.decode(next_images, next_state, next_latent, batch.get("task")),
               "fresh": fresh, "fresh_chunks": self.decode(images, state, fresh, batch.get("task")),
               "next_future": None, "fresh_future": None}
        if self.config.use_world_model:
            out["next_future"], out["fresh_future"] = self.features.imagine_together(
                [(self._memory(batch, NEXT), out["next_chunks"]), (self._memory(batch), out["fresh_chunks"])])
        return out

    def losses(self, batch: dict[str, Tensor]) -> tuple[dict[str, Tensor], dict[str, float]]:
        """The four losses of one step of Algorithm 1, and what to log."""
        c = self.config
        device = self.log_temperature.device
        batch = {k: v.to(device) if isinstance(v, Tensor) else v for k, v in batch.items()}
        batch = self._with_world_model_inputs(batch)
        images, state = self._observation(batch)
        memory = self._memory(batch)
        candidates = self.candidate_chunks(batch)

        # 1st. Action-critic update (Eq. 2), every member toward the ensemble-mean target.
        td_target, _ = self.td_target(batch, candidates["next_chunks"], candidates["next_future"])
        executed_future = None if memory is None else memory.executed_future
        q = self.q_values(self.action_critic, images, state, batch["action"], memory, executed_future)
        action_critic_loss = (q - td_target).pow(2).mean()

        # 2nd. Noise-critic distillation (Eq. 3): Q_w(o, w̃) ≈ Q_a(o, π0(o, w̃); h), w̃ ~ N(0, I).
        fresh = candidates["fresh"]
        with torch.no_grad():
            distillation_target = self.q_values(self.action_critic, images, state, candidates["fresh_chunks"], memory,
                                                candidates["fresh_future"]).mean(0)
        noise_critic_loss = (self.noise_critic(images, state, fresh) - distillation_target).pow(2).mean()

        # 3rd. Noise-actor update: maximize Q_w(o, π_θ(o)) − α log π_θ (the noise critic's
        # parameters are read detached, so this loss moves the actor only).
        latent, log_prob = self.actor(images, state)
        frozen_noise_critic = {k: v.detach() for k, v in self.noise_critic.named_parameters()}
        q_noise = functional_call(self.noise_critic, frozen_noise_critic, (images, state, latent))
        actor_loss = (self.temperature.detach() * log_prob - q_noise).mean()
        temperature_loss = -(self.log_temperature * (log_prob.detach() + c.target_entropy)).mean()

        losses = {"action_critic_loss": action_critic_loss, "noise_critic_loss": noise_critic_loss,
                  "actor_loss": actor_loss, "temperature_loss": temperature_loss}
        return losses, {
            "action_critic_loss": action_critic_loss.item(),
            "noise_critic_loss": noise_critic_loss.item(),
            "actor_loss": actor_loss.item(),
            "temperature_loss": temperature_loss.item(),
            "temperature": self.temperature.item(),
            "q_action_mean": q.mean().item(),
            "q_target_mean": td_target.mean().item(),
            "q_noise_mean": q_noise.mean().item(),
            "entropy": -log_prob.mean().item(),
        }

    @torch.no_grad()
    def executed_chunk_value(self, batch: dict[str, Tensor]) -> Tensor:
        """Q̄_a(o_t, ā_t; h_t) (N,): the ensemble mean of the action critic for the chunks the
        batch's queries executed, with the world model's view of them when enabled (the
        ``wm.*`` inputs from the batch, else from ``world_model_inputs_path``)."""
        batch = self._with_world_model_inputs(batch)
        images, state = self._observation(batch)
        memory = self._memory(batch)
        future = None if memory is None else memory.executed_future
        return self.q_values(self.action_critic, images, state, batch["action"], memory, future).mean(0)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        losses, logs = self.losses(batch)
        return sum(losses.values()), logs

    def update(self) -> None:
        """Polyak-average the target critic toward the action critic."""
        with torch.no_grad():
            for target, source in zip(self.target_critic.parameters(), self.action_critic.parameters(), strict=True):
                target.lerp_(source, self.config.tau)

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

    @torch.no_grad()
    def sample_latent(self, batch: dict[str, Tensor], deterministic: bool | None = None) -> Tensor:
        """w ~ π_θ(·|o) (its tanh-bounded mean when ``deterministic``; default: when evaluating)."""
        deterministic = not self.training if deterministic is None else deterministic
        images, state = self._observation(batch)
        return self.actor(images, state, deterministic=deterministic)[0]

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], deterministic: bool | None = None, **kwargs) -> Tensor:
        images, state = self._observation(batch)
        return self.decode(images, state, self.sample_latent(batch, deterministic), batch.get("task"))

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """The actor picks w (its mean when evaluating), the base decodes H_a actions, the
        first H_q are executed from a queue."""
        if not self._action_queue:
            chunk = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._action_queue.extend(chunk.transpose(0, 1))
        return self._action_queue.popleft()
