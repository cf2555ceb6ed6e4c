"""A small pixel decoder for the paper's qualitative visual predictions (Fig. 2(b)).

It learns z → the camera frames (every camera of the VTLWM, at the dataset's
resolution) from a frozen VTLWM's visual latents z of the training frames, with an MSE
loss, so that ``eval-world-model`` can show what a predicted z_{t+H_f} looks like next to
the real frame.  It is an analysis tool only: no critic, policy or world model ever uses
it, and nothing trains through it into the VTLWM.

The decoder starts as the training frames' mean image (its last layer is zero and its
output bias is that image's logit), so its MSE starts at the mean image's and falls from
there.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

#: Channels of the decoder's feature maps, coarsest first; each stage doubles the resolution.
CHANNELS = (128, 64, 16)
LEARNING_RATE = 3e-3
BATCH_SIZE = 32


class PixelDecoder(nn.Module):
    """z (N, D_z) → frames (N, cameras, 3, height, width) in [0, 1].

    Args:
        latent_mean, latent_std: (D_z) statistics of the training z, to standardize it.
        mean_image: (cameras, 3, height, width) in [0, 1], the training frames' mean: the
            decoder's output before training.
    """

    def __init__(self, latent_mean: Tensor, latent_std: Tensor, mean_image: Tensor):
        super().__init__()
        self.cameras, _, self.height, self.width = mean_image.shape
        scale = 2 ** len(CHANNELS)
        self.base = (math.ceil(self.height / scale), math.ceil(self.width / scale))
        self.register_buffer("latent_mean", latent_mean.float())
        self.register_buffer("latent_std", latent_std.float().clamp_min(1e-6))
        self.register_buffer("mean_image", mean_image.float())
        logit = torch.logit(self.mean_image.clamp(1e-3, 1 - 1e-3))
        self.register_buffer("mean_logit", logit.reshape(-1, self.height, self.width))
        self.project = nn.Linear(len(latent_mean), CHANNELS[0] * self.base[0] * self.base[1])
        stages = []
        for c_in, c_out in zip(CHANNELS, (*CHANNELS[1:], CHANNELS[-1])):
            stages += [nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(c_in, c_out, 3, padding=1), nn.SiLU()]
        self.stages = nn.Sequential(*stages)
        self.out = nn.Conv2d(CHANNELS[-1], 3 * self.cameras, 3, padding=1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, z: Tensor) -> Tensor:
        features = self.project((z - self.latent_mean) / self.latent_std)
        features = self.stages(torch.nn.functional.silu(features).reshape(len(z), CHANNELS[0], *self.base))
        logits = self.out(features)[..., : self.height, : self.width] + self.mean_logit
        return torch.sigmoid(logits).reshape(len(z), self.cameras, 3, self.height, self.width)


def as_float(frames: Tensor) -> Tensor:
    """uint8 frames (as ``encode_dataset`` keeps them) in [0, 1]."""
    return frames.float() / 255


def mean_frame(frames: Tensor, batch_size: int = 256) -> Tensor:
    """The mean (cameras, 3, h, w) in [0, 1] of uint8 ``frames``, a batch at a time."""
    return sum(as_float(chunk).sum(0) for chunk in torch.split(frames, batch_size)) / len(frames)


def train_pixel_decoder(
    z: Tensor, frames: Tensor, steps: int, seed: int, batch_size: int = BATCH_SIZE
) -> tuple[PixelDecoder, list[float]]:
    """Fit a :class:`PixelDecoder` to frozen latents ``z`` (N, D_z) and their uint8
    ``frames`` (N, cameras, 3, h, w) with ``steps`` Adam steps on random minibatches.

    Deterministic given ``seed`` (the initial weights and the batches).  Returns the
    decoder, in eval mode, and each step's training MSE.
    """
    z = z.detach().float()
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        decoder = PixelDecoder(z.mean(0), z.std(0), mean_frame(frames))
    generator = torch.Generator().manual_seed(seed)
    optimizer = torch.optim.Adam(decoder.parameters(), lr=LEARNING_RATE)
    losses = []
    decoder.train()
    for _ in range(steps):
        batch = torch.randint(len(z), (min(batch_size, len(z)),), generator=generator)
        loss = torch.nn.functional.mse_loss(decoder(z[batch]), as_float(frames[batch]))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    return decoder.eval(), losses


@torch.no_grad()
def decode(decoder: PixelDecoder, z: Tensor, batch_size: int = 256) -> Tensor:
    """Frames (N, cameras, 3, h, w) in [0, 1] of latents z (N, D_z), in batches."""
    return torch.cat([decoder(chunk) for chunk in torch.split(z.float(), batch_size)])


def pixel_mse(prediction: Tensor, frames: Tensor) -> float:
    """Mean squared error, in [0, 1] pixel units, of ``prediction`` (frames in [0, 1], or one
    frame for all) against the uint8 ``frames``."""
    return ((prediction - as_float(frames)) ** 2).mean().item()


#: The comparisons of :func:`visual_prediction_scores` (their table columns and headings), in table order.
VISUAL_COMPARISONS = {"decoded_prediction": "decoded VTLWM prediction", "decoded_truth": "decoded true latent",
                      "repeat_frame": "repeat O_t", "mean_image": "training mean image"}


@torch.no_grad()
def visual_prediction_scores(
    decoder: PixelDecoder, predicted_z: Tensor, true_z: Tensor, frames_now: Tensor, frames_future: Tensor
) -> dict[str, float]:
    """Pixel MSE against the real frames O^GT_{t+H_f} (``frames_future``, uint8, one per
    window) of: the decoded predicted z_{t+H_f}, the decoded encoded z_{t+H_f} (the
    decoder's own ceiling), repeating O^GT_t (``frames_now``) and the training mean image."""
    return dict(zip(VISUAL_COMPARISONS, (
        pixel_mse(decode(decoder, predicted_z), frames_future),
        pixel_mse(decode(decoder, true_z), frames_future),
        pixel_mse(as_float(frames_now), frames_future),
        pixel_mse(decoder.mean_image, frames_future),
    )))
