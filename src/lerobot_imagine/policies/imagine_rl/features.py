"""The world-model side of the feature builder Φ_ψ (paper Eq. 8): what the frozen VTLWM
says about a candidate chunk.

For each modality m ∈ {z, τ} the critic gets:

- X^hist: the observed latents of the last H frames (H = 15), with a validity mask
  (frames before the episode's start are invalid);
- X^fut(ā): the VTLWM's autoregressive rollout of H_f = 10 steps under the candidate
  chunk's first H_f actions, the first H_f of the attention's H future slots (the rest
  are padding, invalid, and left out);
- P^prev: the previous window's rollout, the prediction made H_f frames ago under the
  actions actually executed, aligned with the last H_f history slots; slot j is its
  j-step-ahead prediction, so the residual R_j = X^hist − P^prev says how far to trust
  future slot j (Eq. 10).

Inputs come from the replay buffer (per-frame latents encoded once, see
``lerobot_imagine.policies.vtlwm.latents``); only X^fut needs the world model at
gradient-step time.  The learned projections of Φ_ψ live in the critic's attention.
What depends on the memory alone (X^hist, the confidence of each future slot, g^m) is
computed once per memory (:meth:`WorldModelFeatures.remember`) and shared by every chunk
scored from it.  It depends on frozen outputs alone, so a table of buffer rows stores it with
each row (:meth:`WorldModelFeatures.remembered_columns`, read back by
:meth:`WorldModelHistory.from_batch`) and a gradient step reads it instead of computing it.

The paper's ablations (:class:`~.configuration_imagine_rl.CriticAblation`) are what the
tokens say, not the attention's shape: without confidence guidance every future slot has
α = 1 and ρ = 0; history-only marks the future slots invalid (and imagines nothing: X^fut
is zeros, never attended), future-only marks the history slots invalid; the modalities
left out get no tokens at all.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from lerobot_imagine.dataset_keys import WM_EXECUTED_FUTURE, WM_MEMORY, WM_PREFIX

from .confidence import ResidualConfidence, reliability_statistics
from .configuration_imagine_rl import CriticAblation

#: The columns a table stores of :meth:`WorldModelFeatures.remember` per row, under the memory's
#: prefix: ``wm.remembered.<modality>.<field>`` for each field of :class:`ModalityMemory` below.
REMEMBERED_PREFIX = WM_PREFIX + "remembered."
REMEMBERED_FIELDS = ("alpha", "rho", "statistics")


@dataclass
class WorldModelHistory:
    """What the buffer stores for one query step (batch-first).

    history: (B, H, D_x) x = [z, τ̂] of frames t−H+1 .. t;  history_valid: (B, H) bool.
    history_actions: (B, H−1, A) raw actions executed between those frames.
    previous: (B, H_f, D_x) the earlier rollout, aligned with history[:, H−H_f:].
    previous_valid: (B, H_f) bool (false near the episode's start).
    executed_future: (B, H_f, D_x) or None: X^fut under the chunk that was executed.  It
        depends on nothing that learns, so the buffer may store it once and spare the
        critic's TD term a rollout per gradient step.
    remembered: None, or the stored :meth:`WorldModelFeatures.remembered_columns` of this
        memory without their prefix (``<modality>.<field>``), which ``remember`` then reads.
    """

    history: Tensor
    history_valid: Tensor
    history_actions: Tensor
    previous: Tensor
    previous_valid: Tensor
    executed_future: Tensor | None = None
    remembered: dict[str, Tensor] | None = None

    @classmethod
    def from_batch(cls, batch: dict[str, Tensor], prefix: str = "") -> WorldModelHistory:
        keys = [prefix + k for k in WM_MEMORY]
        missing = [k for k in keys if k not in batch]
        if missing:
            raise KeyError(f"The batch lacks the world-model inputs {missing} (use_world_model=true needs them).")
        stored = prefix + REMEMBERED_PREFIX
        remembered = {k.removeprefix(stored): v for k, v in batch.items() if k.startswith(stored)}
        return cls(*(batch[k] for k in keys), batch.get(prefix + WM_EXECUTED_FUTURE), remembered or None)


@dataclass
class ModalityMemory:
    """What one modality's tokens take from the memory alone, the same for every candidate
    chunk scored from that memory (the TD term on ā and the distillation target on ã).

    history: (N, H, D_m) X^hist;  history_valid: (N, H) bool.
    future_valid: (N, H_f) bool, all true: the H_f slots the rollout fills (the padding slots
        after them are invalid and left out); all false with ``world_model_tokens=history``
        (history_valid is all false with ``future``).
    alpha, rho: (N, H_f) confidence and normalized residual of each future slot (Eq. 10);
        1 and 0 with ``confidence_guidance=false``.
    statistics: (N, 4) g^m, the reliability statistics of Eq. 12.
    """

    history: Tensor
    history_valid: Tensor
    future_valid: Tensor
    alpha: Tensor
    rho: Tensor
    statistics: Tensor


@dataclass
class ModalityTokens:
    """One modality's inputs to the confidence-guided cross-attention for one candidate chunk.

    memory: what comes from the memory alone;  future: (N, H_f, D_m) X^fut(ā).
    history_actions: (N, H, A) the action after each history frame (the last one is the
        candidate's first);  future_actions: (N, H_f, A) the candidate's first H_f actions.
    """

    memory: ModalityMemory
    future: Tensor
    history_actions: Tensor
    future_actions: Tensor


class WorldModelFeatures:
    """Builds X^hist, X^fut(ā), P^prev-based confidence per modality from a frozen VTLWM,
    for the modalities and tokens ``ablation`` keeps."""

    def __init__(self, world_model, horizon: int, confidence: ResidualConfidence,
                 ablation: CriticAblation = CriticAblation()):
        self.world_model = world_model
        self.horizon = horizon
        self.confidence = confidence
        self.ablation = ablation
        self.embed_dim = world_model.config.embed_dim
        self.history_length = world_model.config.history
        #: Where each modality the critic reads lies in x = [z, τ̂].
        where = {"z": slice(0, self.embed_dim), "tau": slice(self.embed_dim, None)}
        self.modalities = {name: where[name] for name in ablation.modalities}

    @property
    def reads_future(self) -> bool:
        """Whether the critic attends to X^fut (not with ``world_model_tokens=history``)."""
        return self.ablation.tokens != "history"

    @torch.no_grad()
    def imagine(self, memory: WorldModelHistory, chunks: Tensor) -> Tensor:
        """X^fut: (N, H_f, D_x) under the first H_f actions of chunks (N, H_a, A) (zeros, with
        no rollout, when the critic does not read it)."""
        return self.imagine_together([(memory, chunks)])[0]

    @torch.no_grad()
    def imagine_together(self, pairs: list[tuple[WorldModelHistory, Tensor]]) -> list[Tensor]:
        """X^fut of several (memory, chunks) pairs from one batched rollout."""
        history = torch.cat([m.history for m, _ in pairs])
        if not self.reads_future:
            futures = history.new_zeros(history.shape[0], self.horizon, history.shape[-1])
        else:
            futures = self.world_model.rollout(history, torch.cat([m.history_actions for m, _ in pairs]),
                                               torch.cat([c[:, : self.horizon] for _, c in pairs]))
        return list(futures.split([len(c) for _, c in pairs]))

    def remembered_columns(self, memory: WorldModelHistory) -> dict[str, Tensor]:
        """:meth:`remember` of ``memory`` as the columns a table stores per row (their keys
        without the memory's prefix)."""
        return {f"{REMEMBERED_PREFIX}{name}.{field}": getattr(remembered, field)
                for name, remembered in self.remember(memory).items() for field in REMEMBERED_FIELDS}

    def remember(self, memory: WorldModelHistory) -> dict[str, ModalityMemory]:
        """Per modality the critic reads, what the tokens of any chunk take from ``memory`` alone
        (α, ρ and g^m read from ``memory.remembered`` when it holds them)."""
        n, slots = memory.history.shape[:2]
        h_f = self.horizon
        aligned = memory.history[:, slots - h_f:]
        available = memory.previous_valid & memory.history_valid[:, slots - h_f:]
        device = memory.history.device
        future_valid = torch.full((n, h_f), self.ablation.tokens != "history", dtype=torch.bool, device=device)
        history_valid = memory.history_valid if self.ablation.tokens != "future" else torch.zeros_like(
            memory.history_valid)
        stored = memory.remembered
        wanted = {f"{name}.{field}" for name in self.modalities for field in REMEMBERED_FIELDS}
        if stored is not None and set(stored) != wanted:
            raise KeyError(f"The stored confidence columns {sorted(stored)} are not those of this critic's "
                           f"modalities {sorted(wanted)}: build the table again with this policy.")
        out = {}
        for name, part in self.modalities.items():
            if stored is not None:
                alpha, rho, statistics = (stored[f"{name}.{field}"] for field in REMEMBERED_FIELDS)
            else:
                if self.ablation.confidence_guidance:
                    alpha, rho = self.confidence(aligned[..., part], memory.previous[..., part], available)
                else:
                    alpha = torch.ones(n, h_f, dtype=memory.history.dtype, device=device)
                    rho = torch.zeros_like(alpha)
                statistics = reliability_statistics(alpha, rho, future_valid)
            out[name] = ModalityMemory(
                history=memory.history[..., part], history_valid=history_valid,
                future_valid=future_valid, alpha=alpha, rho=rho, statistics=statistics,
            )
        return out

    def tokens(self, memory: WorldModelHistory, chunks: Tensor, future: Tensor | None = None,
               remembered: dict[str, ModalityMemory] | None = None) -> dict[str, ModalityTokens]:
        """Per modality, the attention's inputs for ``chunks`` (N, H_a, A) scored from
        ``memory``; ``future``: X^fut (N, H_f, D_x) already imagined for them, ``remembered``:
        :meth:`remember` of ``memory`` already computed."""
        if future is None:
            future = self.imagine(memory, chunks)
        if remembered is None:
            remembered = self.remember(memory)
        history_actions = torch.cat([memory.history_actions, chunks[:, :1]], dim=1)
        future_actions = chunks[:, : self.horizon]
        return {
            name: ModalityTokens(memory=remembered[name], future=future[..., part],
                                 history_actions=history_actions, future_actions=future_actions)
            for name, part in self.modalities.items()
        }
