"""``flow_base``: a small flow-matching action-chunk policy with π0's noise-to-chunk map.

::

    cameras (3 × 64²) ──CameraEncoder (shared CNN)──▶ 8×8 tokens per camera ┐
    observation.state ──Linear─────────────────────▶ 1 token ──────────────┼─▶ prefix tokens
                                                                          │  (computed once)
                                             per expert layer: K, V of the prefix ◀┘ = ObservationPrefix
    noise ε (H_a × A), t = 1                                    │
        │   ┌───────────── Euler step: x ← x − v(x, t) / N ─────┼─────────────┐
        └──▶│ action tokens = MLP([Linear(x_t), sin-cos(t)])     ▼             │ × N steps
            │ ExpertLayer × depth: self-attention over the chunk, cross-attention to the prefix,
            │ MLP  ──Linear──▶ velocity v (H_a × A)                           │
            └─────────────────────────────────────────────────────────────────┘
        ▼
    action chunk ā (H_a × A), normalized; the postprocessor unnormalizes it

With torque (``torque_history`` h > 0, TA-VLA-style), the torque history joins the action
expert as one more token of its self-attention sequence, computed once with the prefix:

    observation.torque τ_{t-(h-1)s} .. τ_t (h × 14) ──MLP──▶ 1 torque token ┐
    action tokens (H_a) ────────────────────────────────────────────────────┴─▶ ExpertLayer × depth
        (self-attention over [torque token, action tokens]; the torque token is dropped at the output)
    and with torque_prediction_weight > 0, in training only:
    expert output at the last executed action a_{t+H_q-1} ──Linear──▶ τ̂_{t+H_q} (auxiliary MSE)

Training is π0's flow matching: x_t = t ε + (1 − t) a, the target velocity is ε − a, and
t follows a Beta distribution tilted toward noise.  Sampling integrates from t = 1 to 0.
Because every denoising step reads the prefix only through the per-layer keys and values,
decoding K noises for one observation costs one prefix and K cheap suffix passes.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor, nn

from lerobot_imagine.dataset_keys import OBS_TORQUE

from .configuration_flow_base import FlowBaseConfig


class CameraEncoder(nn.Module):
    """A strided CNN shared by the cameras; each image becomes a grid × grid set of tokens."""

    def __init__(self, channels: list[int], dim: int, grid: int):
        super().__init__()
        layers, previous = [], 3
        for width in channels:
            layers += [nn.Conv2d(previous, width, 3, stride=2, padding=1), nn.GroupNorm(8, width), nn.GELU()]
            previous = width
        self.net = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(grid))
        self.project = nn.Linear(previous, dim)
        self.position = nn.Parameter(torch.randn(grid * grid, dim) * 0.02)

    def forward(self, images: Tensor) -> Tensor:
        """(B, 3, H, W) in [0, 1] → (B, grid², dim)."""
        features = self.net(images * 2.0 - 1.0).flatten(2).transpose(1, 2)
        return self.project(features) + self.position


def split_heads(x: Tensor, heads: int) -> Tensor:
    return x.unflatten(-1, (heads, -1)).transpose(-3, -2)


class ExpertLayer(nn.Module):
    """Pre-norm transformer-decoder layer whose cross-attention keys and values come
    from a precomputed prefix (``prefix_kv``), like π0's KV cache."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int, dropout: float):
        super().__init__()
        self.heads = heads
        self.norm_self, self.norm_cross, self.norm_mlp, self.norm_prefix = (nn.LayerNorm(dim) for _ in range(4))
        self.self_attention = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.query = nn.Linear(dim, dim)
        self.key_value = nn.Linear(dim, 2 * dim)
        self.cross_out = nn.Linear(dim, dim)
        self.mlp = nn.Sequential(
            nn.Linear(dim, mlp_ratio * dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(mlp_ratio * dim, dim)
        )

    def prefix_kv(self, prefix_tokens: Tensor) -> tuple[Tensor, Tensor]:
        key, value = self.key_value(self.norm_prefix(prefix_tokens)).chunk(2, dim=-1)
        return split_heads(key, self.heads), split_heads(value, self.heads)

    def forward(self, x: Tensor, key: Tensor, value: Tensor) -> Tensor:
        h = self.norm_self(x)
        x = x + self.self_attention(h, h, h, need_weights=False)[0]
        query = split_heads(self.query(self.norm_cross(x)), self.heads)
        attended = F.scaled_dot_product_attention(query, key, value)
        x = x + self.cross_out(attended.transpose(-3, -2).flatten(-2))
        return x + self.mlp(self.norm_mlp(x))


def sinusoidal_time(t: Tensor, dim: int) -> Tensor:
    """π0's sine-cosine embedding of the flow time t ∈ [0, 1] (periods 4e-3 .. 4)."""
    fraction = torch.linspace(0.0, 1.0, dim // 2, device=t.device, dtype=torch.float32)
    period = 4e-3 * (4.0 / 4e-3) ** fraction
    angle = 2 * math.pi * t[:, None].float() / period
    return torch.cat([angle.sin(), angle.cos()], dim=-1)


@dataclass
class ObservationPrefix:
    """The observation's per-layer keys and values, computed once and reused by every
    denoising step and every noise of that observation, the prefix tokens they came from
    (B, cameras · grid² + 1, dim; dropped when the rows are repeated), and the torque
    history's token (B, dim) of a torque-aware policy (None without torque)."""

    keys: list[Tensor]
    values: list[Tensor]
    tokens: Tensor | None = None
    torque_token: Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.keys[0].shape[0]

    def repeat_interleave(self, repeats: int) -> ObservationPrefix:
        """Row b of the result is row b // repeats of this prefix (for K noises each)."""
        torque = None if self.torque_token is None else self.torque_token.repeat_interleave(repeats, 0)
        return ObservationPrefix([k.repeat_interleave(repeats, 0) for k in self.keys],
                                 [v.repeat_interleave(repeats, 0) for v in self.values], torque_token=torque)


class FlowBasePolicy(PreTrainedPolicy):
    """The small flow-matching base policy (see the module docstring)."""

    config_class = FlowBaseConfig
    name = "flow_base"

    def __init__(self, config: FlowBaseConfig, dataset_stats: dict | None = None, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        dim = config.dim
        self.camera_encoder = CameraEncoder(config.cnn_channels, dim, config.image_grid)
        self.camera_embedding = nn.Parameter(torch.randn(len(config.cameras), dim) * 0.02)
        self.state_proj = nn.Linear(config.state_dim, dim)
        self.action_in = nn.Linear(config.action_dim, dim)
        self.action_time_mlp = nn.Sequential(nn.Linear(2 * dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.chunk_position = nn.Parameter(torch.randn(config.chunk_size, dim) * 0.02)
        self.layers = nn.ModuleList(ExpertLayer(dim, config.heads, config.mlp_ratio, config.dropout) for _ in range(config.expert_depth))
        self.norm_out = nn.LayerNorm(dim)
        self.action_out = nn.Linear(dim, config.action_dim)
        if config.torque_history:
            self.torque_encoder = nn.Sequential(nn.Linear(config.torque_history * config.torque_dim, dim), nn.GELU(),
                                                nn.Linear(dim, dim))
        if config.torque_prediction_weight:
            self.torque_out = nn.Linear(dim, config.torque_dim)
        self.reset()

    # ---- frames of a training batch ---------------------------------------------------
    def current_frame(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The batch at the current frame.  A torque-aware policy trains on LeRobot's
        observation delta frames, which come for every ``observation.*`` key: (B, T, ...)
        with T = len(observation_delta_indices); the images and the state are read at the
        frame of delta 0.  Acting batches (one frame, no time axis) pass as they are."""
        deltas = self.config.observation_delta_indices
        if deltas is None or batch[OBS_STATE].dim() == 2:
            return batch
        now = deltas.index(0)
        return {**batch, **{key: batch[key][:, now] for key in (*self.config.cameras, OBS_STATE)}}

    def torque_window(self, batch: dict[str, Tensor]) -> Tensor:
        """The torque history (B, torque_history, D), normalized, oldest first, ending with
        the current frame: the first ``torque_history`` delta frames of a training batch,
        or, for an acting batch (B, D), the frames :meth:`select_action` kept, then this
        one.  Missing earlier frames repeat the episode's first, as LeRobot pads frames
        before an episode's start (so the ``_is_pad`` flags of the history are not read:
        a padded frame is the same in training and acting)."""
        torque = batch[OBS_TORQUE]
        if torque.dim() == 3:
            return torque[:, : self.config.torque_history]
        past = list(self._torque_frames)
        if past and past[0].shape != torque.shape:
            raise ValueError(f"flow_base keeps a torque history of batch shape {tuple(past[0].shape)} since its "
                             f"last reset(); this batch's {OBS_TORQUE} has shape {tuple(torque.shape)}. "
                             f"Call reset() when the batch of environments changes.")
        frames = past + [torque]
        span = (self.config.torque_history - 1) * self.config.torque_stride + 1
        frames = [frames[0]] * (span - len(frames)) + frames
        return torch.stack(frames[:: self.config.torque_stride], dim=1)

    # ---- the observation prefix -------------------------------------------------------
    def _images(self, batch: dict[str, Tensor]) -> list[Tensor]:
        size = self.config.image_size
        views = []
        missing = [key for key in self.config.cameras if key not in batch]
        if missing:
            given = sorted(k for k in batch if k.startswith("observation.images."))
            raise ValueError(f"flow_base needs the cameras {', '.join(self.config.cameras)}; "
                             f"{', '.join(missing)} missing from the batch (its cameras: "
                             f"{', '.join(given) or 'none'}).")
        for key in self.config.cameras:
            image = batch[key].float()
            if image.shape[-2:] != (size, size):
                image = F.interpolate(image, size=(size, size), mode="bilinear", align_corners=False)
            views.append(image)
        return views

    def _random_shift(self, images: Tensor, pad: int = 4) -> Tensor:
        """DrQ-style augmentation: pad by replication and crop back at a random whole-pixel
        offset of at most ``pad`` (one ``grid_sample``)."""
        b, _, h, w = images.shape
        padded = F.pad(images, (pad,) * 4, mode="replicate")
        shift = torch.randint(0, 2 * pad + 1, (b, 2), device=images.device).float() - pad
        theta = torch.zeros(b, 2, 3, device=images.device)
        theta[:, 0, 0], theta[:, 1, 1] = w / (w + 2 * pad), h / (h + 2 * pad)
        theta[:, 0, 2], theta[:, 1, 2] = 2 * shift[:, 0] / (w + 2 * pad), 2 * shift[:, 1] / (h + 2 * pad)
        grid = F.affine_grid(theta, (b, 3, h, w), align_corners=False)
        return F.grid_sample(padded, grid, mode="nearest", align_corners=False)

    def prefix_tokens(self, batch: dict[str, Tensor]) -> Tensor:
        """Camera and state tokens (B, grid² · cameras + 1, dim) of a normalized batch."""
        tokens = []
        for i, image in enumerate(self._images(batch)):
            if self.training:
                image = self._random_shift(image)
            tokens.append(self.camera_encoder(image) + self.camera_embedding[i])
        tokens.append(self.state_proj(batch[OBS_STATE].float())[:, None])
        return torch.cat(tokens, dim=1)

    def encode_prefix(self, batch: dict[str, Tensor]) -> ObservationPrefix:
        tokens = self.prefix_tokens(self.current_frame(batch))
        keys, values = zip(*(layer.prefix_kv(tokens) for layer in self.layers), strict=True)
        torque = None
        if self.config.torque_history:
            torque = self.torque_encoder(self.torque_window(batch).float().flatten(1))
        return ObservationPrefix(list(keys), list(values), tokens, torque)

    # ---- the action expert ------------------------------------------------------------
    def expert(self, prefix: ObservationPrefix, x_t: Tensor, t: Tensor) -> Tensor:
        """The action expert's output tokens (B, H_a, dim), one per chunk step."""
        time = sinusoidal_time(t, self.config.dim)[:, None].expand(-1, x_t.shape[1], -1)
        x = self.action_time_mlp(torch.cat([self.action_in(x_t), time], dim=-1)) + self.chunk_position
        if prefix.torque_token is not None:
            x = torch.cat([prefix.torque_token[:, None], x], dim=1)
        for layer, key, value in zip(self.layers, prefix.keys, prefix.values, strict=True):
            x = layer(x, key, value)
        return self.norm_out(x[:, -x_t.shape[1]:])

    def velocity(self, prefix: ObservationPrefix, x_t: Tensor, t: Tensor) -> Tensor:
        """v(x_t, t | o): (B, H_a, A) for flow times t of shape (B,)."""
        return self.action_out(self.expert(prefix, x_t, t))

    def sample_actions(self, prefix: ObservationPrefix, noise: Tensor) -> Tensor:
        """Euler integration from t = 1 (the noise) to t = 0: normalized chunk (B, H_a, A)."""
        steps = self.config.num_inference_steps
        x = noise
        for step in range(steps):
            t = torch.full((x.shape[0],), 1.0 - step / steps, device=x.device)
            x = x - self.velocity(prefix, x, t) / steps
        return x

    def chunk_shape(self) -> tuple[int, int]:
        return (self.config.chunk_size, self.config.action_dim)

    # ---- LeRobot's policy contract -----------------------------------------------------
    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        actions = batch[ACTION]
        noise = torch.randn_like(actions)
        c = self.config
        beta = torch.distributions.Beta(c.time_beta_alpha, c.time_beta_beta)
        t = (beta.sample((actions.shape[0],)) * c.time_scale + c.time_offset).to(actions.device)
        x_t = t[:, None, None] * noise + (1 - t[:, None, None]) * actions
        hidden = self.expert(self.encode_prefix(batch), x_t, t)
        error = F.mse_loss(self.action_out(hidden), noise - actions, reduction="none").mean(-1)
        valid = ~batch["action_is_pad"] if "action_is_pad" in batch else torch.ones_like(error, dtype=torch.bool)
        loss = (error * valid).sum() / valid.sum().clamp(min=1)
        info = {"flow_mse": loss.item()}
        if c.torque_prediction_weight:
            torque_loss = self.torque_prediction_loss(batch, hidden)
            info["torque_mse"] = torque_loss.item()
            loss = loss + c.torque_prediction_weight * torque_loss
        return loss, info

    def torque_prediction_loss(self, batch: dict[str, Tensor], hidden: Tensor) -> Tensor:
        """MSE (normalized units) of τ̂_{t+H_q}, read from the expert's token of the last
        executed action, against the delta frame H_q; frames past the episode's end
        (``observation.torque_is_pad``) do not count."""
        steps = self.config.n_action_steps
        frame = self.config.observation_delta_indices.index(steps)
        predicted = self.torque_out(hidden[:, steps - 1])
        error = F.mse_loss(predicted, batch[OBS_TORQUE][:, frame].float(), reduction="none").mean(-1)
        pad = batch.get(f"{OBS_TORQUE}_is_pad")
        valid = torch.ones_like(error, dtype=torch.bool) if pad is None else ~pad[:, frame].bool()
        return (error * valid).sum() / valid.sum().clamp(min=1)

    def get_optim_params(self) -> dict:
        return self.parameters()

    def reset(self) -> None:
        """Start an episode: no queued actions, no torque history."""
        self._action_queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)
        past = max(self.config.torque_history - 1, 0) * self.config.torque_stride
        self._torque_frames: deque[Tensor] = deque(maxlen=past)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None, **kwargs) -> Tensor:
        self.eval()
        prefix = self.encode_prefix(batch)
        if noise is None:
            noise = torch.randn(prefix.batch_size, *self.chunk_shape(), device=prefix.keys[0].device)
        return self.sample_actions(prefix, noise)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """The next action of the queued chunk, a new chunk every H_q calls.  A torque-aware
        policy also remembers every call's (normalized) torque, for the history of the
        chunks to come; :meth:`reset` forgets it."""
        self.eval()
        if not self._action_queue:
            chunk = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._action_queue.extend(chunk.transpose(0, 1))
        if self.config.torque_history:
            self._torque_frames.append(batch[OBS_TORQUE])
        return self._action_queue.popleft()
