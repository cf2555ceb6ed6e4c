"""A synthetic steering problem whose outcome depends only on the noise: the check that an
RL loop over a frozen base can learn at all, in seconds.

- :class:`NoiseMeanBase`, a frozen "policy" whose chunk repeats the time-average of its
  noise ε over the chunk (every action of the chunk is mean_t ε_t, an A-vector), and whose
  observation features are the state.
- :class:`NoiseSignEnv`, one VLA query long: the observation's ``agent_pos[0]`` is a side
  s = ±1 drawn from the seed; the episode succeeds when the executed actions' first
  joint has the sign of s, and times out otherwise.

Under N(0, I) noise the base succeeds on half the episodes.  Steering the constant cosine
mode of ε (``steered_subspace``, one mode) sets that mean exactly, so an actor that reads
the side and a critic that ranks chunks by it reach 100 %; dead gradients, a sign error in
a loss or a buffer that mixes rows stay at 50 %.
"""

from __future__ import annotations

from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor, nn

from lerobot_imagine.frozen_bases import FrozenNoiseSteerablePolicy

CHUNK, ACTION_DIM, QUERY = 30, 14, 10
CAMERA, IMAGE = "top", 16


class NoiseMeanBase(FrozenNoiseSteerablePolicy):
    """ā_t = mean_t' ε_t' for every t of the chunk; φ(o) = the state (see the module docstring)."""

    policy_type = "noise_mean"

    def __init__(self):
        holder = nn.Linear(1, 1)  # the frozen interface reads the device from a parameter
        holder.config = SimpleNamespace(chunk_size=CHUNK, n_action_steps=QUERY,
                                        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))})
        super().__init__(holder, dict, lambda chunk: chunk)

    @property
    def feature_dim(self) -> int:
        return ACTION_DIM

    def _encode(self, batch) -> Tensor:
        return batch[OBS_STATE].float()

    def _prefix_batch_size(self, prefix: Tensor) -> int:
        return prefix.shape[0]

    def _repeat_prefix(self, prefix: Tensor, repeats: int) -> Tensor:
        return prefix.repeat_interleave(repeats, 0)

    def _prefix_features(self, prefix: Tensor) -> Tensor:
        return prefix

    def _denoise(self, prefix: Tensor, noise: Tensor) -> Tensor:
        return noise.mean(1, keepdim=True).expand_as(noise)


class NoiseSignEnv(gym.Env):
    """One query of ``QUERY`` control steps (see the module docstring).

    Observation: ``pixels`` {``top``: a constant (16, 16, 3) uint8 image}, ``agent_pos`` (14,)
    = [s, 0, ...], ``torque`` (14,) zeros.  Action: (14,) joint targets.  ``info`` has
    ``is_success`` and ``is_severe_failure`` (always false), like the piper sim.
    """

    metadata = {"render_modes": []}
    task_description = "steer the noise to the side the state shows"
    cameras = (CAMERA,)

    def __init__(self):
        self.observation_space = spaces.Dict({
            "pixels": spaces.Dict({CAMERA: spaces.Box(0, 255, (IMAGE, IMAGE, 3), np.uint8)}),
            "agent_pos": spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32),
            "torque": spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32),
        })
        self.action_space = spaces.Box(-np.inf, np.inf, (ACTION_DIM,), np.float32)
        self._side, self._steps, self._signed = 1.0, 0, 0.0

    def _observation(self) -> dict:
        state = np.zeros(ACTION_DIM, np.float32)
        state[0] = self._side
        return {"pixels": {CAMERA: np.full((IMAGE, IMAGE, 3), 128, np.uint8)}, "agent_pos": state,
                "torque": np.zeros(ACTION_DIM, np.float32)}

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        self._side = float(self.np_random.choice([-1.0, 1.0]))
        self._steps, self._signed = 0, 0.0
        return self._observation(), {}

    def step(self, action):
        self._steps += 1
        self._signed += float(action[0]) * self._side
        ended = self._steps >= QUERY
        success = ended and self._signed > 0
        info = {"is_success": success, "is_severe_failure": False}
        return self._observation(), 0.0, success, ended and not success, info


def policy_features() -> tuple[dict, dict]:
    """The ``imagine_rl`` input and output features of this problem."""
    inputs = {f"observation.images.{CAMERA}": PolicyFeature(FeatureType.VISUAL, (3, IMAGE, IMAGE)),
              OBS_STATE: PolicyFeature(FeatureType.STATE, (ACTION_DIM,))}
    return inputs, {ACTION: PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}


def make_problem() -> tuple[NoiseMeanBase, NoiseSignEnv]:
    torch.manual_seed(0)
    return NoiseMeanBase(), NoiseSignEnv()
