"""VTLWM: the visual–torque latent world model (paper Eqs. 5-7), a LeRobot policy type.

    images, V views (B, T, 3, S, S)        torque τ_t (B, T, D_τ)      actions a_t (B, T, A)
        │ one shared ViT encoder (CLS)           │ (τ - μ) / σ                 │ (a - μ) / σ
        ▼                                        ▼                             ▼
    concat V CLS → Linear → BatchNorm → z_t    τ̂_t                         E_a (MLP) → e_t
        └───────────── x_t = [z_t, τ̂_t]  (Eq. 5) ─┘                            │
                              │ Linear                                          │
                              ▼                                                 ▼
            causal transformer over t = 0..H-1, AdaLN-zero(e_t) in every block ◀┘
                              │ Linear
                              ▼
          P_{t+1} = x_t + Δ_t = [P^z_{t+1}, P^τ_{t+1}]   prediction of x_{t+1}  (Eq. 6)

    training (teacher forcing over positions 1..H, Eq. 7):
        L = MSE(P^z_{1:H}, Z_{1:H}) + λ_τ SmoothL1(P^τ_{1:H}, T_{1:H}) + λ_sig SIGReg(Z)
      window pass: a batch of windows of H + 1 frames, each encoded on its own;
      sequence pass: a batch of segments of L frames, each frame encoded once, then cut
        (after the Linear, before the BatchNorm) into the L − H windows of H + 1 frames
        that the same loss reads: one window batch's loss, for L frames' encoder cost.
    imagination: append P_H to the window, drop its oldest state, repeat H_f times.

No pixel reconstruction, no EMA or stop-gradient: SIGReg keeps the embeddings spread.
``encode_observations`` and ``rollout`` are the frozen-inference API the RL critic uses.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor, nn

from lerobot_imagine.dataset_keys import OBS_TORQUE

from .configuration_vtlwm import VTLWMConfig
from .sigreg import SIGReg


def _windows(values: Tensor, length: int) -> Tensor:
    """Every run of ``length`` consecutive positions of ``values`` (B, T, ...):
    (B · (T − length + 1), length, ...), segment by segment, each in order of its start."""
    return values.unfold(1, length, 1).movedim(-1, 2).flatten(0, 1)


@dataclass
class TrainingWindows:
    """What the loss of Eq. 7 reads, window by window (N windows of H + 1 frames).

    states: (N, H + 1, D_x) x of the frames;  modulations: each block's AdaLN parameters of
    the H actions, (N, H, 6·dim);  frame_valid: (N, H + 1) frames inside the episode;
    action_valid: (N, H) actions inside it."""

    states: Tensor
    modulations: list[Tensor]
    frame_valid: Tensor
    action_valid: Tensor


class ViTEncoder(nn.Module):
    """A plain ViT (ViT-Tiny by default) returning the CLS embedding of each image."""

    def __init__(self, image_size: int, patch_size: int, dim: int, depth: int, heads: int, dropout: float):
        super().__init__()
        self.patchify = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)
        n_patches = (image_size // patch_size) ** 2
        self.cls = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos = nn.Parameter(torch.randn(1, n_patches + 1, dim) * 0.02)
        layer = nn.TransformerEncoderLayer(dim, heads, 4 * dim, dropout, activation="gelu", batch_first=True,
                                           norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(dim)

    def forward(self, images: Tensor) -> Tensor:
        tokens = self.patchify(images).flatten(2).transpose(1, 2)
        tokens = torch.cat([self.cls.expand(len(tokens), -1, -1), tokens], dim=1) + self.pos
        return self.norm(self.blocks(tokens))[:, 0]


class AdaLNZeroBlock(nn.Module):
    """Causal self-attention block whose norms are modulated by the action embedding."""

    def __init__(self, dim: int, heads: int, cond_dim: int, dropout: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))
        self.modulation = nn.Linear(cond_dim, 6 * dim)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

    def forward(self, x: Tensor, modulation: Tensor, causal_mask: Tensor, last_only: bool = False) -> Tensor:
        """``modulation``: ``self.modulation(e)`` of the action embeddings, (B, T, 6·dim).
        ``last_only``: return the last position only (B, 1, dim), which attends to all."""
        shift1, scale1, gate1, shift2, scale2, gate2 = modulation.chunk(6, dim=-1)
        h = self.norm1(x) * (1 + scale1) + shift1
        if last_only:
            x, gate1, shift2, scale2, gate2 = (v[:, -1:] for v in (x, gate1, shift2, scale2, gate2))
            x = x + gate1 * self.attn(h[:, -1:], h, h, need_weights=False)[0]
        else:
            x = x + gate1 * self.attn(h, h, h, attn_mask=causal_mask, need_weights=False)[0]
        h = self.norm2(x) * (1 + scale2) + shift2
        return x + gate2 * self.mlp(h)


class CausalPredictor(nn.Module):
    """M_Ω: maps states x_0..x_{T-1} and action embeddings e_0..e_{T-1} to P_1..P_T.

    It predicts the change of state, P_{t+1} = x_t + Δ_t, with Δ's output layer starting at
    zero: an untrained predictor repeats the last state, and training learns the motion.
    """

    def __init__(self, state_dim: int, cond_dim: int, config: VTLWMConfig):
        super().__init__()
        dim = config.predictor_dim
        self.inp = nn.Linear(state_dim, dim)
        self.pos = nn.Parameter(torch.randn(1, config.history, dim) * 0.02)
        self.blocks = nn.ModuleList(
            AdaLNZeroBlock(dim, config.predictor_heads, cond_dim, config.dropout) for _ in range(config.predictor_depth)
        )
        self.norm = nn.LayerNorm(dim)
        self.out = nn.Linear(dim, state_dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, states: Tensor, action_embeddings: Tensor) -> Tensor:
        return self.predict(states, self.modulations(action_embeddings))

    def modulations(self, action_embeddings: Tensor) -> list[Tensor]:
        """Each block's AdaLN parameters for every action embedding (per position, so a
        rollout computes them once for the whole action sequence)."""
        return [block.modulation(action_embeddings) for block in self.blocks]

    def predict(self, states: Tensor, modulations: list[Tensor], last_only: bool = False) -> Tensor:
        """P_1..P_T (or only P_T with ``last_only``: what a rollout step keeps)."""
        t = states.shape[1]
        mask = torch.triu(torch.full((t, t), float("-inf"), device=states.device), diagonal=1)
        h = self.inp(states) + self.pos[:, :t]
        for i, (block, modulation) in enumerate(zip(self.blocks, modulations, strict=True)):
            h = block(h, modulation, mask, last_only=last_only and i == len(self.blocks) - 1)
        return (states[:, -1:] if last_only else states) + self.out(self.norm(h))


class VTLWMPolicy(PreTrainedPolicy):
    config_class = VTLWMConfig
    name = "vtlwm"

    def __init__(self, config: VTLWMConfig, dataset_stats: dict | None = None, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.cameras = config.cameras
        d_z, d_tau, d_a = config.embed_dim, config.torque_dim, config.action_dim
        self.encoder = ViTEncoder(config.image_size, config.patch_size, d_z, config.encoder_depth,
                                  config.encoder_heads, config.dropout)
        self.fuse = nn.Sequential(nn.Linear(len(self.cameras) * d_z, d_z), nn.BatchNorm1d(d_z))
        self.action_encoder = nn.Sequential(
            nn.Linear(d_a, config.action_embed_dim), nn.SiLU(), nn.Linear(config.action_embed_dim, config.action_embed_dim)
        )
        self.predictor = CausalPredictor(d_z + d_tau, config.action_embed_dim, config)
        self.sigreg = SIGReg(config.sigreg_projections, config.sigreg_knots)
        stats = dataset_stats or {}
        for name, key, dim in (("torque", OBS_TORQUE, d_tau), ("action", "action", d_a)):
            mean = torch.as_tensor(stats.get(key, {}).get("mean", torch.zeros(dim)), dtype=torch.float32)
            std = torch.as_tensor(stats.get(key, {}).get("std", torch.ones(dim)), dtype=torch.float32)
            self.register_buffer(f"{name}_mean", mean.reshape(dim))
            self.register_buffer(f"{name}_std", std.reshape(dim).clamp_min(1e-6))

    @property
    def state_dim(self) -> int:
        return self.config.embed_dim + self.config.torque_dim

    # -- Eq. 5: x_t = [z_t, τ̂_t],  e_t = E_a(a_t) -----------------------------------------
    def fused_features(self, views: list[Tensor]) -> Tensor:
        """The cameras' CLS embeddings fused by the Linear, before the BatchNorm: (N, D_z)
        for ``views``, one (N, 3, h, w) tensor in [0, 1] per camera."""
        size = self.config.image_size
        cls = []
        for images in views:
            if images.shape[-2:] != (size, size):
                images = F.interpolate(images, size=(size, size), mode="bilinear", align_corners=False)
            cls.append(self.encoder(images * 2.0 - 1.0))
        return self.fuse[0](torch.cat(cls, dim=-1))

    def encode_images(self, views: list[Tensor]) -> Tensor:
        """z for N frames: ``views`` holds one (N, 3, h, w) tensor in [0, 1] per camera."""
        return self.fuse[1](self.fused_features(views))

    def encode_observations(self, images: dict[str, Tensor], torque: Tensor) -> Tensor:
        """x = [z, τ̂] for frames of any leading shape: images[cam] (..., 3, h, w), torque (..., D_τ) raw."""
        lead = torque.shape[:-1]
        views = [images[cam].reshape(-1, *images[cam].shape[-3:]) for cam in self.cameras]
        z = self.encode_images(views).reshape(*lead, -1)
        return torch.cat([z, (torque - self.torque_mean) / self.torque_std], dim=-1)

    def embed_actions(self, actions: Tensor) -> Tensor:
        return self.action_encoder((actions - self.action_mean) / self.action_std)

    # -- Eq. 6: one-step prediction, and the autoregressive rollout ------------------------
    def predict(self, states: Tensor, actions: Tensor) -> Tensor:
        """P_{t+1} for every t: states (B, T, D_x) and raw actions (B, T, A), T <= H."""
        return self.predictor(states, self.embed_actions(actions))

    def rollout(self, states: Tensor, past_actions: Tensor, future_actions: Tensor) -> Tensor:
        """Imagine ``future_actions.shape[-2]`` steps after the observed window.

        Args:
            states: (B, H, D_x) the observed x_{t-H+1..t}.
            past_actions: (B, H-1, A) the actions taken between them.
            future_actions: (B, F, A) or (B, K, F, A) for K candidate chunks per window,
                raw; the first is applied at t.
        Returns:
            (B, F, D_x) or (B, K, F, D_x): predicted x_{t+1..t+F}.
        """
        if future_actions.dim() == 4:
            b, k = future_actions.shape[:2]
            flat = self.rollout(
                states.repeat_interleave(k, 0), past_actions.repeat_interleave(k, 0), future_actions.flatten(0, 1)
            )
            return flat.reshape(b, k, *flat.shape[1:])
        # The window of H states slides by one per step and its actions with it; the AdaLN
        # parameters of every action are computed once, and each step runs the last block
        # for the newest position only (the only prediction a step keeps).
        h = states.shape[1]
        modulations = self.predictor.modulations(self.embed_actions(torch.cat([past_actions, future_actions], 1)))
        window, predictions = states, []
        for step in range(future_actions.shape[1]):
            nxt = self.predictor.predict(window, [m[:, step : step + h] for m in modulations], last_only=True)
            predictions.append(nxt)
            window = torch.cat([window[:, 1:], nxt], dim=1)
        return torch.cat(predictions, dim=1)

    # -- Eq. 7: training ------------------------------------------------------------------
    def training_windows(self, batch: dict[str, Tensor]) -> TrainingWindows:
        """The windows a training batch holds, their frames encoded (see ``training_pass``).

        A window batch is its own windows.  A segment batch's frames are encoded once and
        cut into the segment's windows (those whose first frame is in the episode), in
        segment-then-start order; the fused features are cut before the BatchNorm, so its
        batch statistics are those of the same windows given as a window batch."""
        c = self.config
        frames, length = batch[OBS_TORQUE].shape[1], c.frames_per_sample
        if frames != length or batch["action"].shape[1] < length - 1:
            raise ValueError(
                f"The VTLWM's {c.training_pass} pass trains on {length} frames and {length - 1} actions a sample; "
                f"got {frames} frames and {batch['action'].shape[1]} actions (set observation/action delta "
                f"indices from the config).")
        frame_valid = torch.ones(batch[OBS_TORQUE].shape[:2], dtype=torch.bool, device=batch[OBS_TORQUE].device)
        if f"{OBS_TORQUE}_is_pad" in batch:
            frame_valid = ~batch[f"{OBS_TORQUE}_is_pad"].bool()
        action_valid = torch.ones_like(frame_valid[:, :-1])
        if "action_is_pad" in batch:
            action_valid = ~batch["action_is_pad"][:, : length - 1].bool()
        views = [batch[cam].flatten(0, 1) for cam in self.cameras]
        features = self.fused_features(views).unflatten(0, frame_valid.shape)
        torque = (batch[OBS_TORQUE] - self.torque_mean) / self.torque_std
        modulations = self.predictor.modulations(self.embed_actions(batch["action"][:, : length - 1]))
        if c.training_pass == "sequence":
            h = c.history
            keep = _windows(frame_valid, h + 1)[:, 0]  # windows that start inside the episode
            if not keep.any():
                raise ValueError("No window of this segment batch starts inside an episode "
                                 f"({OBS_TORQUE}_is_pad marks every window's first frame).")
            features, torque, frame_valid = (_windows(v, h + 1)[keep] for v in (features, torque, frame_valid))
            action_valid = _windows(action_valid, h)[keep]
            modulations = [_windows(m, h)[keep] for m in modulations]
        z = self.fuse[1](features.flatten(0, 1)).unflatten(0, features.shape[:2])
        return TrainingWindows(torch.cat([z, torque], dim=-1), modulations, frame_valid, action_valid)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        h, d_z = self.config.history, self.config.embed_dim
        windows = self.training_windows(batch)
        states = windows.states
        predictions = self.predictor.predict(states[:, :h], windows.modulations)
        targets = states[:, 1:]
        # Frames past an episode's end come padded: leave them out of every term.
        valid = windows.frame_valid[:, 1:] & windows.action_valid
        weight = valid.unsqueeze(-1).float()
        count = weight.sum().clamp_min(1.0)
        loss_z = ((predictions[..., :d_z] - targets[..., :d_z]) ** 2 * weight).sum() / (count * d_z)
        loss_torque = (
            F.smooth_l1_loss(predictions[..., d_z:], targets[..., d_z:], reduction="none") * weight
        ).sum() / (count * self.config.torque_dim)
        loss_sigreg = self.sigreg(states[..., :d_z], mask=windows.frame_valid)
        loss = loss_z + self.config.lambda_torque * loss_torque + self.config.lambda_sigreg * loss_sigreg
        return loss, {
            "loss_z": loss_z.item(),
            "loss_torque": loss_torque.item(),
            "loss_sigreg": loss_sigreg.item(),
        }

    # -- LeRobot policy contract ----------------------------------------------------------
    def get_optim_params(self) -> dict:
        return self.parameters()

    def reset(self) -> None:
        """Stateless between episodes."""

    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        raise NotImplementedError("VTLWM is a world model: it predicts states, not actions. Use rollout().")

    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        raise NotImplementedError("VTLWM is a world model: it predicts states, not actions. Use rollout().")
